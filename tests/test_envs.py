"""The two-cube env contract: checkers, determinism, reward, batching, run-time task/difficulty, errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from envs import ENV_IDS, NOMINAL_DELTA, OBS_CUBE1_POS, OBS_CUBE2_POS, OBS_DIM, TASKS, make_env, render_frames
from envs.levers import PlacedStart
from envs.two_cube import AIR_HEIGHT, MIN_SEPARATION, TwoCubeEnv, per_cube_reward, sparse_reward, success


def _two_cube(env: gym.Env) -> TwoCubeEnv:
    base = env.unwrapped
    assert isinstance(base, TwoCubeEnv)
    return base


def _rollout(env: gym.Env, seed: int, steps: int) -> list[tuple]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out: list[tuple] = [(obs,)]
    for _ in range(steps):
        out.append(env.step(rng.uniform(-1.0, 1.0, size=4).astype(np.float32)))
    return out


def _assert_same(a: object, b: object) -> None:
    """Exact equality, recursing into dicts, tuples and lists."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for key in a:
            _assert_same(a[key], b[key])
    elif isinstance(a, tuple | list):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        np.testing.assert_array_equal(a, b)


def test_constants() -> None:
    assert ENV_IDS == ("TwoCube-T-v0", "TwoCube-A1-v0", "TwoCube-A2-v0")
    assert TASKS == ("A1", "A2", "T") and NOMINAL_DELTA == 0.005
    for env_id in ENV_IDS:
        assert gym.spec(env_id).max_episode_steps == 150


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env(env_id: str) -> None:
    gym_check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env(env_id: str) -> None:
    sb3_check_env(gym.make(env_id).unwrapped)  # SB3's checker reads compute_reward off the env itself


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_spaces(env_id: str) -> None:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (OBS_DIM,) == (40,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (6,)
    np.testing.assert_array_equal(obs["observation"][OBS_CUBE1_POS], obs["achieved_goal"][:3])
    np.testing.assert_array_equal(obs["observation"][OBS_CUBE2_POS], obs["achieved_goal"][3:])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_rollout(env_id: str) -> None:
    _assert_same(_rollout(gym.make(env_id), 7, 30), _rollout(gym.make(env_id), 7, 30))
    first = _rollout(gym.make(env_id), 8, 0)[0][0]
    assert not np.array_equal(first["desired_goal"], _rollout(gym.make(env_id), 7, 0)[0][0]["desired_goal"])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reward_contract(env_id: str) -> None:
    env = gym.make(env_id)
    for obs, reward, _, _, info in _rollout(env, 1, 60)[1:]:
        assert reward == _two_cube(env).compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert info["is_success"] == float(reward == 0.0)
        assert set(info) >= {"is_success", "is_success_nominal", "dist_cube1", "dist_cube2", "moved_cube1"}
        assert "moved_cube2" in info


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_compute_reward_batched(env_id: str) -> None:
    env = _two_cube(gym.make(env_id))
    rng = np.random.default_rng(0)
    for shape in [(5,), (4, 3)]:
        desired = rng.uniform(0.0, 1.0, size=(*shape, 6))
        achieved = desired + rng.normal(0.0, 0.004, size=desired.shape)
        reward = env.compute_reward(achieved, desired, {})
        assert reward.shape == shape and reward.dtype == np.float32
        assert set(np.unique(reward)) <= {0.0, -1.0}
        pairs = zip(achieved.reshape(-1, 6), desired.reshape(-1, 6), strict=True)
        flat = [env.compute_reward(a, d, {}) for a, d in pairs]
        np.testing.assert_array_equal(reward.ravel(), flat)


def test_sparse_reward_counts_the_right_cubes() -> None:
    desired = np.zeros(6)
    only_cube1 = np.array([0.004, 0.0, 0.0, 0.2, 0.0, 0.0])
    both = np.array([0.0, 0.004, 0.0, 0.0, 0.0, -0.004])
    assert sparse_reward(only_cube1, desired, "A1", 0.005) == 0.0
    assert sparse_reward(only_cube1, desired, "A2", 0.005) == -1.0
    assert sparse_reward(only_cube1, desired, "T", 0.005) == -1.0
    assert sparse_reward(both, desired, "T", 0.005) == 0.0
    assert sparse_reward(both, desired, "T", 0.004) == -1.0  # success needs distance < delta
    assert success(np.stack([only_cube1, both]), np.zeros((2, 6)), "A2", 0.005).tolist() == [False, True]


@pytest.mark.parametrize("task", TASKS)
def test_per_cube_reward_pays_each_required_cube_and_keeps_success(task: str) -> None:
    """The working variant: -1 / -0.5 / 0 by cubes placed on A2 and T, eq. (5) on A1; 0 exactly on success."""
    desired = np.zeros((4, 6))
    near, far = 0.004, 0.2
    achieved = np.array(
        [[far, 0, 0, far, 0, 0], [near, 0, 0, far, 0, 0], [far, 0, 0, 0, near, 0], [0, near, 0, near, 0, 0]]
    )
    reward = per_cube_reward(achieved, desired, task, 0.005)
    expected = [-1.0, 0.0, -1.0, 0.0] if task == "A1" else [-1.0, -0.5, -0.5, 0.0]
    assert reward.dtype == np.float32 and reward.tolist() == expected
    np.testing.assert_array_equal(reward == 0.0, success(achieved, desired, task, 0.005))
    assert per_cube_reward(achieved, desired, task, 0.004)[3] == -1.0  # success needs distance < delta
    env = TwoCubeEnv(task=task)
    np.testing.assert_array_equal(
        env.compute_reward(achieved, desired, None), sparse_reward(achieved, desired, task, env.delta)
    )


@pytest.mark.parametrize("task", TASKS)
def test_layout(task: str) -> None:
    env = TwoCubeEnv(task=task)
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        cubes, targets = obs["achieved_goal"].reshape(2, 3), obs["desired_goal"].reshape(2, 3)
        rest = env.height_offset
        np.testing.assert_allclose(cubes[:, 2], rest, atol=1e-6)
        assert targets[0, 2] == rest
        points = [*cubes, targets[0]]
        if task == "A1":
            np.testing.assert_array_equal(targets[1], cubes[1])
        else:
            points.append(targets[1])
            if task == "T":
                assert AIR_HEIGHT[0] <= targets[1, 2] - rest <= AIR_HEIGHT[1]
            else:
                assert targets[1, 2] == rest
        gaps = [np.linalg.norm(p - q) for i, p in enumerate(points) for q in points[i + 1 :]]
        assert min(gaps) >= MIN_SEPARATION - 1e-6


@pytest.mark.parametrize("task", TASKS)
def test_placed_start(task: str) -> None:
    """PlacedStart(env, 1) puts cube 1 on its target in A2 and T (A1 is untouched); 0 keeps the standard reset."""
    standard, placed = TwoCubeEnv(task=task), PlacedStart(TwoCubeEnv(task=task), 1.0)
    for seed in range(10):
        obs, _ = standard.reset(seed=seed)
        obs_p, _ = placed.reset(seed=seed)
        cubes, goal = obs_p["achieved_goal"].reshape(2, 3), obs_p["desired_goal"].reshape(2, 3)
        np.testing.assert_array_equal(obs_p["desired_goal"], obs["desired_goal"])
        np.testing.assert_allclose(cubes[1], obs["achieved_goal"][3:], atol=1e-9)
        if task == "A1":
            np.testing.assert_allclose(obs_p["achieved_goal"], obs["achieved_goal"], atol=1e-9)
        else:
            assert np.linalg.norm(cubes[0] - goal[0]) < 1e-6
            _, _, _, _, info = placed.step(np.zeros(4, dtype=np.float32))
            assert info["dist_cube1"] < 0.005 and info["is_success_nominal"] == 0.0  # cube 2 is still to place
    _assert_same(_rollout(PlacedStart(TwoCubeEnv(task=task), 0.0), 3, 5), _rollout(standard, 3, 5))
    with pytest.raises(ValueError, match="placed_start"):
        PlacedStart(TwoCubeEnv(task=task), 1.5)


def test_set_task_and_difficulty_on_every_subprocess() -> None:
    vec = SubprocVecEnv([lambda: make_env("T") for _ in range(2)], start_method="fork")
    try:
        achieved = np.array([[0.01, 0.0, 0.0, 0.3, 0.0, 0.0]])
        desired = np.zeros((1, 6))
        assert [float(r[0]) for r in vec.env_method("compute_reward", achieved, desired, {})] == [-1.0, -1.0]
        vec.env_method("set_difficulty", 0.02)
        vec.env_method("set_task", "A1")
        assert vec.get_attr("delta") == [0.02, 0.02] and vec.get_attr("task") == ["A1", "A1"]
        assert [float(r[0]) for r in vec.env_method("compute_reward", achieved, desired, {})] == [0.0, 0.0]
    finally:
        vec.close()


def test_is_success_nominal_ignores_delta() -> None:
    env = make_env("A1", delta=10.0)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert reward == 0.0 and info["is_success"] == 1.0 and info["is_success_nominal"] == 0.0


@pytest.mark.parametrize("delta", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_delta(delta: float) -> None:
    with pytest.raises(ValueError, match="delta"):
        make_env("T", delta=delta)
    env = TwoCubeEnv()
    with pytest.raises(ValueError, match="delta"):
        env.set_difficulty(delta)
    with pytest.raises(ValueError, match="delta"):
        sparse_reward(np.zeros(6), np.zeros(6), "T", delta)


def test_bad_task_and_action() -> None:
    with pytest.raises(ValueError, match="unknown task 'B'"):
        TwoCubeEnv(task="B")
    env = TwoCubeEnv()
    with pytest.raises(ValueError, match="unknown task"):
        env.set_task("t")
    with pytest.raises(ValueError, match="unknown task"):
        sparse_reward(np.zeros(6), np.zeros(6), "A3", 0.01)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))


def test_make_env_accepts_ids() -> None:
    assert _two_cube(make_env("TwoCube-A2-v0")).task == "A2"
    spec = make_env("FetchPush-v4").spec
    assert spec is not None and spec.id == "FetchPush-v4"


def test_render_rgb_array() -> None:
    env = make_env("T", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = np.asarray(env.render())
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_render_frames() -> None:
    env = make_env("A2", render_mode="rgb_array", width=32, height=32)
    frames = render_frames(env, lambda obs: np.zeros(4, dtype=np.float32), seed=0, every=75)
    assert len(frames) == 3 and all(frame.shape == (32, 32, 3) for frame in frames)
