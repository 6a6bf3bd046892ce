"""Issue #18's levers: each is off by default (the paper as written), and does what its docstring says."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from tiny import TINY_HER, Still

import envs
import methods
from envs.levers import AirTarget, GraspedStart, HandoverStart, PlacedStart, StartLever
from envs.two_cube import (
    AIR_HEIGHT,
    HANDOVER_CLEARANCE,
    HOVER_HEIGHT,
    MIN_SEPARATION,
    OBS_CUBE1_REL_POS,
    OBS_CUBE2_POS,
    OBS_CUBE2_REL_POS,
    OBS_GRIPPER_STATE,
    Layout,
    TwoCubeEnv,
    held_for_air,
    relay_goals,
)
from methods import state
from methods.base import Budget, Policy
from methods.buffer import CurriculumHerBuffer, PerSliceRelabel
from methods.callbacks import TrainingCallbacks
from methods.core import HerDDPG
from methods.policy import SB3Policy
from protocols.evaluation import CheckpointEvaluator
from protocols.trials import Trial, resolved_config

H = 20


def _indexed_buffer(goal_slices: int) -> CurriculumHerBuffer:
    """A buffer of one episode whose achieved goal at step t is (t, t, t, 1000 + t, ...): a relabelled
    slice tells which future index it came from; the real desired goal is -1 everywhere."""
    env = envs.make_env("A2")
    buf = CurriculumHerBuffer(
        100,
        env.observation_space,
        env.action_space,
        env=None,
        n_sampled_goal=4,
        goal_selection_strategy="future",
        compute_reward=lambda ag, g: np.zeros(len(ag), dtype=np.float32),
        relabel=PerSliceRelabel(goal_slices) if goal_slices > 1 else None,
    )
    buf.add_episode(_indexed_episode())
    return buf


def _indexed_episode() -> dict[str, np.ndarray]:
    """One episode whose achieved goal at step t is (t, t, t, 1000 + t, ...), the real desired goal -1."""
    t = np.arange(H + 1, dtype=np.float64)[:, None]
    return {
        "obs": np.zeros((H + 1, envs.OBS_DIM)),
        "achieved_goal": np.hstack([np.repeat(t, 3, 1), np.repeat(1000 + t, 3, 1)]),
        "desired_goal": -np.ones((H + 1, 6)),
        "actions": np.zeros((H, 4)),
        "rewards": -np.ones(H),
    }


@pytest.mark.parametrize("slices", [1, 2])
def test_relabelling_takes_each_goal_slice_from_the_real_goal_or_one_future_index(slices: int) -> None:
    np.random.seed(0)
    buf = _indexed_buffer(slices)
    batch = buf.sample(4000)
    step = batch.observations["achieved_goal"].numpy()[:, 0]
    goal = batch.observations["desired_goal"].numpy()
    relabelled = goal[: int(buf.her_ratio * 4000)]
    cube1, cube2 = relabelled[:, 0:3], relabelled[:, 3:6]
    assert np.all(cube1 == cube1[:, :1]) and np.all(cube2 == cube2[:, :1])  # a slice moves as a whole
    real1, real2 = cube1[:, 0] == -1, cube2[:, 0] == -1
    if slices == 1:  # HER: the whole goal from one future achieved goal
        assert not real1.any() and not real2.any()
        np.testing.assert_array_equal(cube2[:, 0] - 1000, cube1[:, 0])
    else:  # each slice keeps the real target with probability 1/2, independently
        assert 0.45 < real1.mean() < 0.55 and 0.45 < real2.mean() < 0.55
        assert abs(np.mean(real1 & real2) - 0.25) < 0.04
        both = ~real1 & ~real2
        np.testing.assert_array_equal(cube2[both, 0] - 1000, cube1[both, 0])  # one future index per sample
    future1 = ~real1
    assert np.all(cube1[future1, 0] >= step[: len(relabelled)][future1])  # 'future': never the past
    np.testing.assert_array_equal(goal[len(relabelled) :], -1)  # the rest of the batch is real


def test_per_cube_relabelling_rewards_cube_1_placed_with_cube_2_anywhere() -> None:
    """The A2 goal the issue names: cube 1's real target with cube 2's slice relabelled. An episode holds
    cube 1 1 cm from its target (placed at delta = 5 cm) while cube 2 drifts 4 cm: joint relabelling never
    shows the network cube 1's real target (it relabels cube 1's slice too), per-cube relabelling does, and
    those goals are rewarded."""
    rewards = {}
    for relabel in ("joint", "per_cube"):
        method = methods.make_method("tatd_her", {**TINY_HER, "stages": ["A2"], "relabel": relabel})
        model, _ = method.build("A2", Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
        model.get_env().env_method("set_difficulty", 0.05)
        buf = model.replay_buffer
        t = np.linspace(0, 1, H + 1)[:, None]
        target = np.array([1.3, 0.7, 0.42, 1.2, 0.9, 0.42])
        cube1 = np.repeat(target[None, :3] + [0.01, 0, 0], H + 1, 0)
        achieved = np.hstack([cube1, target[3:] + 0.2 + 0.04 * t * [1, 0, 0]])
        buf.add_episode(
            {
                "obs": np.zeros((H + 1, envs.OBS_DIM)),
                "achieved_goal": achieved,
                "desired_goal": np.repeat(target[None], H + 1, 0),
                "actions": np.zeros((H, 4)),
                "rewards": -np.ones(H),
            }
        )
        np.random.seed(1)
        batch = buf.sample(2000)
        kept1 = np.all(batch.observations["desired_goal"].numpy()[:, :3] == target[:3].astype(np.float32), axis=1)
        moved2 = np.linalg.norm(batch.observations["desired_goal"].numpy()[:, 3:] - target[3:], axis=1) > 0.01
        rewards[relabel] = batch.rewards.numpy()[kept1 & moved2, 0]
    assert len(rewards["joint"]) == 0
    assert len(rewards["per_cube"]) > 300 and np.all(rewards["per_cube"] == 0)


def test_per_cube_relabelling_needs_the_two_cube_goal() -> None:
    with pytest.raises(ValueError, match="two-cube tasks only"):
        methods.make_method("her", {**TINY_HER, "relabel": "per_cube"}).train("FetchPush-v4", Budget(300, 150), 0)
    with pytest.raises(ValueError, match="relabel must be"):
        methods.make_method("her", {"relabel": "slices"}).train("A2", Budget(300, 150), 0)


@pytest.mark.parametrize("task", envs.TASKS)
def test_fetch_layout_draws_targets_independently_of_the_cubes(task: str) -> None:
    standard, fetch = TwoCubeEnv(task=task), TwoCubeEnv(task=task, layout="fetch")
    near: int | np.signedinteger[Any] = 0
    separated_near: int | np.signedinteger[Any] = 0
    for seed in range(300):
        obs, _ = fetch.reset(seed=seed)
        cubes, goals = obs["achieved_goal"].reshape(2, 3), obs["desired_goal"].reshape(2, 3)
        assert np.linalg.norm(cubes[0] - cubes[1]) >= MIN_SEPARATION - 1e-6  # no overlap
        if task != "A1":
            assert np.linalg.norm(goals[0] - goals[1]) >= MIN_SEPARATION - 1e-6
        else:
            np.testing.assert_array_equal(goals[1], cubes[1])
        near += np.linalg.norm(cubes[0] - goals[0]) < 0.05
        obs_s, _ = standard.reset(seed=seed)
        separated_near += np.linalg.norm(obs_s["achieved_goal"][:3] - obs_s["desired_goal"][:3]) < 0.05
    assert separated_near == 0 and 5 <= near <= 40  # ~3-6% of episodes start with cube 1 within 5 cm
    with pytest.raises(ValueError, match="unknown layout"):
        TwoCubeEnv(task=task, layout="grid")


def test_fetch_a2_layout_draws_a1_as_the_default_and_a2_and_t_as_fetch() -> None:
    for task in envs.TASKS:
        reference = "separated" if task == "A1" else "fetch"
        mixed, same = TwoCubeEnv(task=task, layout="fetch_a2"), TwoCubeEnv(task=task, layout=reference)
        for seed in range(100):
            obs, _ = mixed.reset(seed=seed)
            expected, _ = same.reset(seed=seed)
            np.testing.assert_array_equal(obs["desired_goal"], expected["desired_goal"])
            np.testing.assert_array_equal(obs["achieved_goal"], expected["achieved_goal"])
    # and the two references differ on these seeds (on A1 too), so the comparisons above can tell them apart
    for task in ("A1", "A2"):
        standard, fetch = TwoCubeEnv(task=task), TwoCubeEnv(task=task, layout="fetch")
        goals = [
            (standard.reset(seed=s)[0]["desired_goal"], fetch.reset(seed=s)[0]["desired_goal"]) for s in range(100)
        ]
        assert any(not np.array_equal(a, b) for a, b in goals)


def test_fetch_layout_reaches_the_training_envs_only() -> None:
    method = methods.make_method("tatd_her", {**TINY_HER, "stages": ["A2"], "layout": "fetch"})
    model, _ = method.build("A2", Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
    assert [layout.name for layout in model.get_env().get_attr("layout")] == ["fetch"]
    evaluator = CheckpointEvaluator("T", 2, 10000)  # the runner's: T, and the stage the trial is on
    try:
        evaluator(SB3Policy(model.policy), "A2")
        scored = evaluator.main.envs + evaluator.staged.envs
        assert len(scored) == 4 and {cast(TwoCubeEnv, e.unwrapped).layout.name for e in scored} == {"separated"}
    finally:
        evaluator.close()


def test_a_layout_of_one_s_own_is_a_small_class() -> None:
    class Anywhere(Layout):
        name = "anywhere"

        def apart(self, n_points: int) -> tuple[np.ndarray, np.ndarray]:
            return np.array([], dtype=int), np.array([], dtype=int)  # nothing kept apart: cubes may overlap

    env = TwoCubeEnv(task="A2", layout=Anywhere())
    gaps = []
    for seed in range(200):
        obs, _ = env.reset(seed=seed)
        gaps.append(np.linalg.norm(obs["achieved_goal"][:3] - obs["achieved_goal"][3:]))
    assert min(gaps) < MIN_SEPARATION  # never so under the shipped layouts (the tests above)


def test_placed_start_wraps_the_training_envs_only_and_only_when_set() -> None:
    for placed, wrapped in ((0.0, False), (0.5, True)):
        method = methods.make_method("tatd_her", {**TINY_HER, "stages": ["A2"], "placed_start": placed})
        model, _ = method.build("A2", Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
        outer = model.get_env().envs[0]
        assert isinstance(outer, state.ReplayableReset)  # outermost, so its record covers the levers' draws
        env: Any = outer.env
        assert isinstance(env, PlacedStart) == wrapped
        if wrapped:
            assert (env.probability, env.cube) == (0.5, "cube1")
            model.get_env().env_method("set_task", "T")  # the curriculum's calls reach the env through it
            assert env.unwrapped.task == "T"


def start_levers(task: str, settings: dict[str, Any]) -> tuple[type, ...]:
    """The reset-lever wrappers of a TATD-HER training env on ``task`` under ``settings``, outermost first."""
    method = methods.make_method("tatd_her", {**TINY_HER, "stages": [task], **settings})
    model, _ = method.build(task, Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
    env, found = model.get_env().envs[0].env, []  # inside methods.state.ReplayableReset
    while isinstance(env, StartLever):
        found.append(type(env))
        env = env.env
    return tuple(found)


def test_grasped_start_holds_cube_2_in_the_gripper_on_t_only_and_keeps_the_layouts() -> None:
    grasped, plain = GraspedStart(TwoCubeEnv(task="T"), 1.0), TwoCubeEnv(task="T")
    for seed in range(5):
        obs, _ = grasped.reset(seed=seed)
        ref, _ = plain.reset(seed=seed)
        np.testing.assert_array_equal(obs["desired_goal"], ref["desired_goal"])  # the same layout draw
        np.testing.assert_allclose(obs["achieved_goal"][:3], ref["achieved_goal"][:3], atol=1e-4)  # cube 1 stays
        o = obs["observation"]
        assert np.linalg.norm(o[OBS_CUBE2_REL_POS]) < 0.01  # cube 2 at the gripper, between the fingers
        assert 0.02 < o[OBS_GRIPPER_STATE].sum() < 0.06  # closed on a 5 cm cube, not on nothing
        start = obs["achieved_goal"][5]
        env = grasped.unwrapped
        for _ in range(10):  # closed fingers and up: the cube goes up with the gripper
            obs, *_ = env.step(np.array([0.0, 0.0, 1.0, -1.0]))
        assert obs["achieved_goal"][5] > start + 0.1
        assert np.linalg.norm(obs["observation"][OBS_CUBE2_REL_POS]) < 0.01
        for _ in range(10):  # open fingers: it drops
            obs, *_ = env.step(np.array([0.0, 0.0, 0.0, 1.0]))
        assert obs["achieved_goal"][5] < start
    for task in ("A1", "A2"):  # no air target: the reset is the plain one
        obs, _ = GraspedStart(TwoCubeEnv(task=task), 1.0).reset(seed=0)
        ref, _ = TwoCubeEnv(task=task).reset(seed=0)
        np.testing.assert_array_equal(obs["achieved_goal"], ref["achieved_goal"])
    with pytest.raises(ValueError, match="grasped_start must be a probability"):
        GraspedStart(TwoCubeEnv(), 1.5)
    # the training envs get it, inside-out after a placed start, only when set; evaluation never builds it
    for settings, kinds in (
        ({}, ()),
        ({"grasped_start": 0.5}, (GraspedStart,)),
        ({"grasped_start": 0.5, "placed_start": 0.5}, (GraspedStart, PlacedStart)),
    ):
        assert start_levers("T", settings) == kinds
    with pytest.raises(ValueError, match="grasped_start applies to the two-cube tasks only"):
        methods.make_method("her", {"grasped_start": 0.5}).train("FetchPush-v4", Budget(300, 150), 0)


def test_handover_start_rests_the_open_gripper_above_cube_1_placed_on_t_only() -> None:
    """`handover_start`: on T cube 1 lies on its target and the open gripper rests 1-4 cm above it, cube 2 and
    the targets as the plain reset drew them, nothing moving on no-op steps; where cube 2 stands within the
    clearance of cube 1's target (a finger would start inside it: Fetch-layout seeds 108, 124, 132, 175 before the
    clearance) the reset is the plain one; A1 and A2 draw and reset as they do; the training envs get it, and not
    with a grasped start."""
    for layout in ("separated", "fetch"):
        handover, plain = HandoverStart(TwoCubeEnv(task="T", layout=layout), 1.0), TwoCubeEnv(task="T", layout=layout)
        heights, kept_plain = [], []
        for seed in [*range(40), 108, 124, 132, 175]:
            obs, _ = handover.reset(seed=seed)
            ref, _ = plain.reset(seed=seed)
            np.testing.assert_array_equal(obs["desired_goal"], ref["desired_goal"])  # the same layout draw
            np.testing.assert_allclose(obs["achieved_goal"][3:], ref["achieved_goal"][3:], atol=1e-9)  # cube 2 stays
            near = np.linalg.norm(ref["achieved_goal"][3:5] - ref["desired_goal"][:2]) < HANDOVER_CLEARANCE
            if near:
                np.testing.assert_array_equal(obs["observation"], ref["observation"])
                kept_plain.append(seed)
                continue
            np.testing.assert_allclose(obs["achieved_goal"][:3], obs["desired_goal"][:3], atol=1e-6)  # cube 1 placed
            rel = obs["observation"][OBS_CUBE1_REL_POS]  # cube 1 minus the grip point
            assert np.linalg.norm(rel[:2]) < 1e-3 and HOVER_HEIGHT[0] - 1e-3 < -rel[2] < HOVER_HEIGHT[1] + 1e-3
            assert obs["observation"][OBS_GRIPPER_STATE].sum() > 0.09  # open
            heights.append(-rel[2])
            env = handover.unwrapped
            for _ in range(5):  # at rest: no action moves nothing
                after, *_ = env.step(np.array([0.0, 0.0, 0.0, 1.0]))
            np.testing.assert_allclose(after["achieved_goal"], obs["achieved_goal"], atol=1e-4)
            np.testing.assert_allclose(after["observation"][OBS_CUBE1_REL_POS], rel, atol=2e-3)
        assert len(heights) > 10 and np.ptp(heights) > 0.015
        assert {108, 124, 132, 175} <= set(kept_plain) or layout == "separated"
    for task in ("A1", "A2"):  # the seeded reset and the next: no draw of the lever's on them
        lever, ref_env = HandoverStart(TwoCubeEnv(task=task), 1.0), TwoCubeEnv(task=task)
        for seed in (0, None):
            np.testing.assert_array_equal(
                lever.reset(seed=seed)[0]["observation"], ref_env.reset(seed=seed)[0]["observation"]
            )
    assert start_levers("T", {"handover_start": 0.5, "placed_start": 0.5}) == (HandoverStart, PlacedStart)
    with pytest.raises(ValueError, match="set one of them"):
        methods.make_method("tatd_her", {"handover_start": 0.5, "grasped_start": 0.5})


def test_air_target_lifts_a_share_of_a2_s_cube_2_targets_over_the_same_layouts() -> None:
    """`air_target`: on A2 cube 2's target rises by a height T draws, cubes and cube 1's target as without it,
    and the env scores the lifted target; A1 and T reset as they do; the training envs get it when set."""
    lifted, plain = AirTarget(TwoCubeEnv(task="A2"), 1.0), TwoCubeEnv(task="A2")
    for seed in range(5):
        obs, ref = lifted.reset(seed=seed)[0], plain.reset(seed=seed)[0]
        np.testing.assert_array_equal(obs["achieved_goal"], ref["achieved_goal"])
        np.testing.assert_array_equal(obs["desired_goal"][:5], ref["desired_goal"][:5])
        assert AIR_HEIGHT[0] <= obs["desired_goal"][5] - ref["desired_goal"][5] <= AIR_HEIGHT[1]
        _, reward, *_ = lifted.step(np.zeros(4))
        assert reward == -1.0  # cube 2 rests on the table, under its target: not placed
    share = AirTarget(TwoCubeEnv(task="A2"), 0.3)
    heights = np.array([share.reset(seed=s)[0]["desired_goal"][5] for s in range(200)])
    assert 0.2 < np.mean(heights > plain.unwrapped.height_offset + 0.01) < 0.4
    for task in ("A1", "T"):
        obs, ref = AirTarget(TwoCubeEnv(task=task), 1.0).reset(seed=0)[0], TwoCubeEnv(task=task).reset(seed=0)[0]
        np.testing.assert_array_equal(obs["desired_goal"], ref["desired_goal"])
    with pytest.raises(ValueError, match="air_target must be a probability"):
        AirTarget(TwoCubeEnv(), 1.5)
    for settings, kinds in (({}, ()), ({"air_target": 0.5, "placed_start": 0.5}, (AirTarget, PlacedStart))):
        assert start_levers("A2", settings) == kinds
    assert "air_target" not in resolved_config("tatd_her", {})


def _trial_id(overrides: dict[str, Any]) -> str:
    config = resolved_config("tatd_her", overrides)
    return Trial(
        method="tatd_her",
        seed=0,
        config=config,
        overrides=overrides,
        task="T",
        total_steps=1000,
        stage_steps={},
        eval_interval=500,
        eval_episodes=2,
        eval_task="T",
        eval_delta=0.005,
        eval_seed=10000,
        protocol="p",
    ).id


def test_levers_unset_leave_trial_ids_alone_and_set_change_them() -> None:
    plain = _trial_id({})
    assert "relabel" not in resolved_config("tatd_her", {}) and "layout" not in resolved_config("tatd_her", {})
    spelled = {"relabel": "joint", "layout": "separated", "greedy_share": 0.0, "delta_final_train": None}
    assert _trial_id(spelled) == plain  # a lever spelled at its default is the paper's trial
    ids = {_trial_id({"relabel": "per_cube"}), _trial_id({"layout": "fetch"}), _trial_id({"greedy_share": 0.25})}
    assert len(ids) == 3 and plain not in ids


SET_ONLY_DEFAULTS = {
    "init_from": "",
    "init_keeps_delta": False,
    "stage_snapshots": False,
    "placed_start": 0.0,
    "placed_cube": "cube1",
    "grasped_start": 0.0,
    "air_target": 0.0,
    "reward": "sparse",
    "relabel": "joint",
    "layout": "separated",
    "swap_cubes": 0.0,
    "goal_norm": "running",
    "twin_critics": False,
    "twin_target": "min",
    "target_noise": 0.0,
    "target_noise_clip": 0.5,
    "explore_delta": False,
    "random_keeps_grip": False,
    "hold_air": 0.0,
    "greedy_share": 0.0,
    "relay_share": 0.0,
    "air_ramp": 0,
    "air_ramp_start": 0.10,
    "air_relabel": 0.0,
    "smooth_delta": False,
    "delta_rule": "linear",
    "delta_level": 0.3,
    "delta_rungs": 20,
    "delta_window": 64,
    "delta_back_level": None,
    "twin_delta": False,
    "reward_delta": False,
    "reward_delta_final": False,
    "delta_hold_level": None,
    "delta_final_train": None,
    "action_l2_final": None,
    "delta_hold_steps": 0,
    "handover_start": 0.0,
}
"""A SET_ONLY field at its default is left out of a trial's settings and id: changing the default would
silently change what every committed trial that left it unset means. Add new fields here; never edit one."""


def test_the_defaults_left_out_of_trial_ids_never_change() -> None:
    defaults = {f.name: f.default for f in dataclasses.fields(methods.HerConfig)}
    assert {name: defaults[name] for name in methods.HerConfig.SET_ONLY} == SET_ONLY_DEFAULTS


def test_cube_swap_permutation_is_the_observation_of_the_cubes_exchanged() -> None:
    import mujoco

    env = TwoCubeEnv(task="A2")
    obs, _ = env.reset(seed=4)
    for _ in range(5):  # let the cubes and the arm move a little, so no entry is trivially equal
        env.step(np.array([0.3, -0.2, 0.1, 0.5]))
    mujoco.mj_forward(env.model, env.data)  # a step's observation reads the kinematics before its integration
    obs = env._get_obs()
    qpos = env.data.qpos.copy()
    c1, c2 = (slice(a, a + 7) for a in env._cube_qpos)
    env.data.qpos[c1], env.data.qpos[c2] = qpos[c2], qpos[c1]
    qvel = env.data.qvel.copy()
    v1, v2 = (
        slice(a, a + 6)
        for a in env.model.jnt_dofadr[[env._model_names.joint_name2id[f"object{i}:joint"] for i in (0, 1)]]
    )
    env.data.qvel[v1], env.data.qvel[v2] = qvel[v2], qvel[v1]
    mujoco.mj_forward(env.model, env.data)
    swapped = env._get_obs()
    np.testing.assert_allclose(obs["observation"][envs.CUBE_SWAP_OBS], swapped["observation"], atol=1e-6)
    np.testing.assert_allclose(obs["achieved_goal"][envs.CUBE_SWAP_GOAL], swapped["achieved_goal"], atol=1e-9)
    assert sorted(envs.CUBE_SWAP_OBS) == list(range(envs.OBS_DIM))


@pytest.mark.parametrize("task", ["A1", "A2"])
def test_swap_cubes_exchanges_a_share_of_the_batch_on_symmetric_tasks_only(task: str) -> None:
    method = methods.make_method("tatd_her", {**TINY_HER, "stages": [task], "swap_cubes": 0.5, "her_k": 0})
    model, _ = method.build(task, Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
    buf = model.replay_buffer
    target = np.array([1.3, 0.7, 0.42, 1.2, 0.9, 0.42])
    cubes = target + np.array([0.001, 0, 0, 0.2, 0, 0])  # cube 1 placed, cube 2 20 cm off
    buf.add_episode(
        {
            "obs": np.tile(np.arange(envs.OBS_DIM, dtype=float), (H + 1, 1)),
            "achieved_goal": np.repeat(cubes[None], H + 1, 0),
            "desired_goal": np.repeat(target[None], H + 1, 0),
            "actions": np.zeros((H, 4)),
            "rewards": -np.ones(H),
        }
    )
    np.random.seed(2)
    batch = buf.sample(2000)
    swapped = batch.observations["observation"].numpy()[:, 3] == 6
    assert np.all(batch.next_observations["observation"].numpy()[:, 3][swapped] == 6)
    goal = batch.observations["desired_goal"].numpy()
    if task == "A1":  # eq. (5) counts cube 1 only: swapping would change the task, so nothing is swapped
        assert not swapped.any() and np.all(batch.rewards.numpy() == 0)
        return
    assert 0.45 < swapped.mean() < 0.55
    assert np.allclose(goal[swapped][:, :3], target[3:], atol=1e-6)
    assert np.allclose(batch.observations["achieved_goal"].numpy()[swapped][:, 3:], cubes[:3], atol=1e-6)
    assert np.all(batch.rewards.numpy() == -1)  # eq. (6) is symmetric: still one cube off, either way


def test_success_rule_steps_delta_down_only_when_training_succeeds_and_restarts_each_stage() -> None:
    from methods.curriculum import Curriculum, Stage, SuccessRule

    cur = Curriculum([Stage("A1", 10_000, 0), Stage("A2", 10_000, 0)], 0.05, 0.005, None, SuccessRule(0.5, 3, 4))
    assert cur.delta == pytest.approx(0.05)
    cur.end_cycle(100, [True, False, False, False])  # 0.25 < 0.5: stays
    assert cur.delta == pytest.approx(0.05)
    cur.end_cycle(200, [True, True, True, True])  # the last 4 reach 1.0: one rung down
    assert cur.delta == pytest.approx(0.035) and cur.recent == []
    cur.end_cycle(300, [True, True])  # fewer than the window since the step: stays
    assert cur.delta == pytest.approx(0.035)
    for step in (400, 500, 600):
        cur.end_cycle(step, [True] * 4)
    assert cur.delta == pytest.approx(0.005)  # three rungs: at D_kn, and no further
    cur.end_cycle(700, [True] * 4)
    assert cur.delta == pytest.approx(0.005)
    assert cur.end_cycle(10_000) and cur.stage.task == "A2" and cur.delta == pytest.approx(0.05)


def test_evaluated_rule_steps_delta_down_on_the_runner_s_success_at_the_current_delta() -> None:
    from methods.curriculum import Curriculum, Stage, SuccessRule

    rule = SuccessRule(0.5, 2, 4, signal="evaluation")
    cur = Curriculum([Stage("A1", 10_000, 0), Stage("A2", 10_000, 0)], 0.05, 0.005, None, rule)
    cur.end_cycle(100, [True] * 8)  # training episodes do not move it
    assert cur.delta == pytest.approx(0.05)
    cur.observe({"success_stage": 0.0, "success_delta_stage": 0.4})  # below the level: stays
    assert cur.delta == pytest.approx(0.05)
    cur.observe({"success_stage": 0.0})  # no evaluation at the current delta (a runner without it): stays
    assert cur.delta == pytest.approx(0.05)
    cur.observe({"success_stage": 0.0, "success_delta_stage": 0.5})  # one rung per checkpoint
    assert cur.delta == pytest.approx(0.0275)
    cur.observe({"success_delta_stage": 1.0})
    cur.observe({"success_delta_stage": 1.0})
    assert cur.delta == pytest.approx(0.005)  # at D_kn, and no further
    assert cur.end_cycle(10_000) and cur.stage.task == "A2" and cur.delta == pytest.approx(0.05)


def test_evaluated_rule_steps_back_up_when_the_stage_s_5cm_success_falls() -> None:
    from methods.curriculum import Curriculum, Stage, SuccessRule

    rule = SuccessRule(0.5, 2, 4, signal="evaluation", back_level=0.8)
    cur = Curriculum([Stage("A1", 10_000, 0), Stage("A2", 10_000, 0)], 0.05, 0.005, None, rule)
    cur.observe({"success_delta_stage": 1.0, "success_5cm_stage": 0.7})  # at the first rung: nowhere back to
    assert cur.delta == pytest.approx(0.05)
    cur.observe({"success_delta_stage": 1.0, "success_5cm_stage": 0.9})
    cur.observe({"success_delta_stage": 1.0, "success_5cm_stage": 0.8})  # at the level: not below it
    assert cur.delta == pytest.approx(0.005)
    cur.observe({"success_delta_stage": 1.0, "success_5cm_stage": 0.6})  # back wins over down
    assert cur.delta == pytest.approx(0.0275)
    cur.observe({"success_delta_stage": 1.0})  # no 5 cm score: the plain rule
    assert cur.delta == pytest.approx(0.005)
    plain = Curriculum([Stage("A1", 10_000, 0)], 0.05, 0.005, None, SuccessRule(0.5, 2, 4, signal="evaluation"))
    plain.observe({"success_delta_stage": 1.0, "success_5cm_stage": 0.0})  # without back_level: down
    assert plain.delta == pytest.approx(0.0275)


def test_hold_level_keeps_the_last_stage_at_its_first_rung_until_that_level() -> None:
    from methods.curriculum import Curriculum, Stage, SuccessRule

    rule = SuccessRule(0.5, 2, 4, signal="evaluation", back_level=0.3, hold_level=0.9)
    cur = Curriculum([Stage("A2", 10_000, 0), Stage("T", 10_000, 0)], 0.05, 0.005, None, rule)
    cur.observe({"success_delta_stage": 0.5, "success_5cm_stage": 0.5})  # not the last stage: the plain level
    assert cur.delta == pytest.approx(0.0275)
    assert cur.end_cycle(10_000) and cur.stage.task == "T" and cur.delta == pytest.approx(0.05)
    cur.observe({"success_delta_stage": 0.8, "success_5cm_stage": 0.8})  # T's first rung: 0.8 < 0.9 holds it
    assert cur.delta == pytest.approx(0.05)
    cur.observe({"success_delta_stage": 0.9, "success_5cm_stage": 0.9})
    assert cur.delta == pytest.approx(0.0275)
    cur.observe({"success_delta_stage": 0.5, "success_5cm_stage": 0.5})  # later rungs: the plain level again
    assert cur.delta == pytest.approx(0.005)
    cur.observe({"success_delta_stage": 0.0, "success_5cm_stage": 0.2})  # back up twice, to the first rung ...
    cur.observe({"success_delta_stage": 0.0, "success_5cm_stage": 0.2})
    cur.observe({"success_delta_stage": 0.6, "success_5cm_stage": 0.6})  # ... which needs the hold level again
    assert cur.delta == pytest.approx(0.05)


@pytest.mark.parametrize("rule", [None, "evaluation"])
def test_delta_final_train_tightens_the_last_stage_once_it_is_down_to_delta_end(rule: str | None) -> None:
    """A2 then T, delta 5 cm -> 0.5 cm (eq. 1 over 2 cycles, or 2 rungs by the evaluated rule): A2 ends at 0.5
    cm; T anneals as before and then trains at 0.3 cm, not 0.5; without the lever it stays at 0.5."""
    from methods.curriculum import Curriculum, Stage, SuccessRule

    def deltas(final_train: float | None) -> list[float]:
        success = SuccessRule(0.5, 2, 4, signal="evaluation") if rule else None
        stages = [Stage("A2", 10_000, 2), Stage("T", 10_000, 2)]
        cur = Curriculum(stages, 0.05, 0.005, None, success, final_train)
        seen = []
        for _ in range(2):  # each stage: three steps of its anneal
            for _ in range(3):
                seen.append(cur.delta)
                if rule:
                    cur.observe({"success_delta_stage": 1.0})
                else:
                    cur.end_cycle(cur.stage_start + 1)
            cur.end_cycle(cur.stage_start + 10_000)  # A2's budget spent: T begins (T's changes nothing)
        return seen

    assert deltas(0.003) == pytest.approx([0.05, 0.0275, 0.005, 0.05, 0.0275, 0.003])
    assert deltas(None) == pytest.approx([0.05, 0.0275, 0.005, 0.05, 0.0275, 0.005])


def checkpoint_deltas(level: dict[str, float], metrics: Callable[[int], dict[str, float]]) -> list[float]:
    """The delta at each checkpoint of a 750-step A1 curriculum trained by the method (evaluated rule, delta from 1.0
    to 0.5 in 2 rungs at level 0.5, plus ``level``), whose runner scores step ``s`` with ``metrics(s)``."""
    method = methods.make_method(
        "tatd_her",
        {**TINY_HER, "stages": ["A1"], "delta_start": 1.0, "delta_end": 0.5, "delta_rule": "evaluated"}
        | {"delta_rungs": 2, "delta_level": 0.5, **level},
    )
    calls: list[float] = []

    def runner(step: int, policy: Any, extras: Any) -> dict[str, float]:
        calls.append(extras["delta"])
        return metrics(step)

    method.train("A1", Budget(750, 150), 0, on_checkpoint=runner)
    return calls


def test_delta_hold_level_reaches_the_curriculum_through_the_method() -> None:
    """Through the method, on a one-stage curriculum (its last): delta leaves its first rung at the hold level."""
    calls = checkpoint_deltas(
        {"delta_hold_level": 0.9},
        lambda step: {"success_stage": 0.0, "success_delta_stage": 1.0 if step >= 450 else 0.6},
    )
    assert calls == pytest.approx([1.0, 1.0, 1.0, 0.75, 0.5])


@pytest.mark.parametrize(
    ("steps", "expected"), [(0, [1.0] * 5), (300, [1.0, 1.0, 1.0, 0.75, 0.5]), (150, [1.0, 1.0, 0.75, 0.5, 0.5])]
)
def test_delta_hold_steps_ends_the_hold_after_that_many_steps_of_the_last_stage(steps: int, expected: list) -> None:
    """Through the method, 150-step cycles, the stage scoring 0.6 at every checkpoint: under a hold level of 0.9
    delta never leaves its first rung; with the hold limited to 300 (150) steps, the checkpoints in the first two
    cycles (one) hold, the later ones move delta at ``delta_level``; the limit is refused without a hold level."""
    scores = {"success_stage": 0.0, "success_delta_stage": 0.6}
    calls = checkpoint_deltas({"delta_hold_level": 0.9, "delta_hold_steps": steps}, lambda step: scores)
    assert calls == pytest.approx(expected)
    with pytest.raises(ValueError, match="delta_hold_steps limits delta_hold_level's hold"):
        methods.HerConfig(delta_rule="evaluated", delta_hold_steps=300)


def test_delta_final_train_reaches_the_curriculum_through_the_method() -> None:
    """Through the method, on a one-stage curriculum (its last): once delta is down to delta_end it trains tighter."""
    scores = {"success_stage": 0.0, "success_delta_stage": 1.0}
    calls = checkpoint_deltas({"delta_final_train": 0.25}, lambda step: scores)
    assert calls == pytest.approx([1.0, 0.75, 0.25, 0.25, 0.25])


def test_delta_back_level_reaches_the_curriculum_through_the_method() -> None:
    """Through the method: a checkpoint whose stage success at 5 cm is below the level moves delta back."""
    calls = checkpoint_deltas(
        {"delta_back_level": 0.5},
        lambda step: {"success_stage": 0.0, "success_delta_stage": 1.0, "success_5cm_stage": float(step != 450)},
    )
    assert calls == pytest.approx([1.0, 0.75, 0.5, 0.75, 0.5])


def test_the_runner_scores_the_stage_at_the_curriculum_s_delta_too() -> None:
    from protocols.evaluation import CheckpointEvaluator

    scorer = CheckpointEvaluator("T", 4, 10_000)
    try:
        plain = scorer(cast(Policy, Still()), "A2")
        loose = scorer(cast(Policy, Still()), "A2", training_delta=1.0)  # every cube is within 1 m of its target
        tight = scorer(cast(Policy, Still()), "A2", training_delta=0.001)
    finally:
        scorer.close()
    assert "success_delta_stage" not in plain
    assert loose["success_delta_stage"] == 1.0 and tight["success_delta_stage"] == 0.0
    assert loose["success_stage"] == tight["success_stage"] == 0.0  # the score stays at the nominal 0.5 cm


def test_success_rule_reads_the_training_episodes_of_a_run() -> None:
    """Through the method: at a delta every episode meets (1 m), delta steps down every window."""
    method = methods.make_method(
        "tatd_her",
        {**TINY_HER, "stages": ["A1"], "delta_start": 1.0, "delta_end": 0.5, "delta_rule": "success"}
        | {"delta_rungs": 2, "delta_window": 1, "delta_level": 1.0},
    )
    calls: list = []
    method.train("A1", Budget(600, 150), 0, on_checkpoint=lambda s, p, e: calls.append(e["delta"]))
    assert calls == pytest.approx([1.0, 0.75, 0.5, 0.5])


def test_evaluated_rule_reads_the_runner_s_metrics_of_a_run() -> None:
    """Through the method: delta steps down after each checkpoint the runner scores at the level."""
    method = methods.make_method(
        "tatd_her",
        {**TINY_HER, "stages": ["A1"], "delta_start": 1.0, "delta_end": 0.5, "delta_rule": "evaluated"}
        | {"delta_rungs": 2, "delta_level": 0.5},
    )
    calls: list = []

    def runner(step: int, policy: Any, extras: Any) -> dict[str, float]:
        calls.append(extras["delta"])
        return {"success_stage": 0.0, "success_delta_stage": 0.0 if step == 150 else 1.0}

    method.train("A1", Budget(600, 150), 0, on_checkpoint=runner)
    assert calls == pytest.approx([1.0, 1.0, 0.75, 0.5])


class _StatsAtSwitchToT(BaseCallback):
    """Records the goal statistics (the normaliser's and the networks') at the start of T's first cycle,
    after the training callbacks ``of`` moved the envs there."""

    def __init__(self, of: TrainingCallbacks) -> None:
        super().__init__()
        self.of = of
        self.seen: list = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        if self.of.stage == "T" and not self.seen:
            model: Any = self.model
            ext = model.actor.features_extractor
            self.seen.append(
                (model.normalizer.goal.mean.copy(), model.normalizer.goal.std.copy(), ext.goal_std.numpy().copy())
            )


def test_goal_statistics_after_a_switch_to_t_clip_air_targets_unless_fixed_to_the_workspace() -> None:
    """The normaliser after A1 -> A2, as T begins: HER's running goal statistics have seen table-top goals
    only, so goal 2's height has the 1 cm floor as its std and every air target clips to one value; the
    workspace statistics keep air targets 5-30 cm up apart. (So in a short run: in long ones cubes knocked
    off the table widen the std, which `tatd probe goals` measures on saved states.)"""
    budget = Budget(1200, 600, {"A1": 300, "A2": 300, "T": 600})
    clipped = {}
    for goal_norm in ("running", "workspace"):
        method = methods.make_method("tatd_her", {**TINY_HER, "goal_norm": goal_norm})
        model, curriculum = method.build("T", budget, seed=0, workdir=None)  # type: ignore[attr-defined]
        training = TrainingCallbacks(10**9, None, curriculum)
        callback = _StatsAtSwitchToT(training)
        model.learn(1200, callback=CallbackList([training, callback]))
        mean, std, used = callback.seen[0]
        np.testing.assert_allclose(used, std, rtol=1e-6)  # what the networks use
        rest = envs.TwoCubeEnv().height_offset
        heights = (rest + np.array([0.05, 0.15, 0.30]) - mean[5]) / std[5]
        clipped[goal_norm] = np.clip(heights, -5, 5)
        if goal_norm == "running":
            assert std[5] == pytest.approx(0.01)  # the floor: no table-top goal varies in height
    assert np.ptp(clipped["running"]) < 1e-3  # 5, 15 and 30 cm up look alike
    assert np.all(np.diff(clipped["workspace"]) > 0.5) and np.all(np.abs(clipped["workspace"]) < 5)


def test_placed_cube_either_places_cube_1_or_cube_2_on_a2_and_cube_1_on_t() -> None:
    placed = {}
    for task in ("A2", "T"):
        env = PlacedStart(TwoCubeEnv(task=task), 1.0, "either")
        counts = [0, 0]
        for seed in range(60):
            obs, _ = env.reset(seed=seed)
            dist = np.linalg.norm(obs["achieved_goal"].reshape(2, 3) - obs["desired_goal"].reshape(2, 3), axis=1)
            assert (dist < 1e-6).sum() == 1  # exactly one cube starts on its target
            counts[int(np.argmin(dist))] += 1
        placed[task] = counts
    assert placed["T"] == [60, 0] and min(placed["A2"]) >= 15
    standard = PlacedStart(TwoCubeEnv(task="A2"), 1.0)
    obs, _ = standard.reset(seed=0)
    assert np.linalg.norm(obs["achieved_goal"][:3] - obs["desired_goal"][:3]) < 1e-6  # default: cube 1
    with pytest.raises(ValueError, match="unknown placed_cube"):
        PlacedStart(TwoCubeEnv(), 1.0, "cube2")
    with pytest.raises(ValueError, match="two-cube tasks only"):
        PlacedStart(envs.make_env("FetchPush-v4"), 1.0)


def test_per_cube_relabelling_leaves_a1_to_her_s_relabelling() -> None:
    """A1's reward counts cube 1 alone: there the lever samples exactly what HER's relabelling samples."""
    goals = {}
    for relabel in ("joint", "per_cube"):
        method = methods.make_method("tatd_her", {**TINY_HER, "stages": ["A1"], "relabel": relabel})
        model, _ = method.build("A1", Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
        buf = model.replay_buffer
        buf.add_episode(_indexed_episode())
        np.random.seed(3)
        goals[relabel] = buf.sample(500).observations["desired_goal"].numpy()
    np.testing.assert_array_equal(goals["joint"], goals["per_cube"])


def test_explore_delta_scales_noise_and_random_actions_with_delta_and_only_when_set(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Through the method on two sub-envs, under the success rule stepping delta 1 -> 0.75 -> 0.5 m: every
    cycle acts with HER's exploration times delta / D_k0 (the noise SB3 hands to the actions, each sub-env's,
    and the random-action probability), as the checkpoints' extras report; off, no such column."""
    from methods.core import HerDDPG

    used: list = []
    sample = HerDDPG._sample_action

    def spy(self: Any, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> Any:
        used.append((sorted({float(n._sigma[0]) for n in action_noise.noises}), self.random_eps))
        return sample(self, learning_starts, action_noise, n_envs)

    monkeypatch.setattr(HerDDPG, "_sample_action", spy)
    settings = {**TINY_HER, "n_envs": 2, "stages": ["A1"], "delta_start": 1.0, "delta_end": 0.5}
    settings |= {"delta_rule": "success", "delta_rungs": 2, "delta_window": 1, "delta_level": 1.0}
    settings |= {"noise_eps": 0.2, "random_eps": 0.3}
    rows: list = []
    method = methods.make_method("tatd_her", {**settings, "explore_delta": True})
    method.train("A1", Budget(1200, 300), 0, on_checkpoint=lambda s, p, e: rows.append(e))
    assert [r["delta"] for r in rows] == pytest.approx([1.0, 0.75, 0.5, 0.5])
    assert [r["noise_eps"] for r in rows] == pytest.approx([0.2, 0.15, 0.1, 0.1])
    assert [r["random_eps"] for r in rows] == pytest.approx([0.3, 0.225, 0.15, 0.15])
    per_cycle = envs.episode_steps(envs.env_id("A1"))  # one episode per sub-env per cycle: H vectorised steps
    assert len(used) == 4 * per_cycle
    cycles = used[::per_cycle]
    assert [c[0] for c in cycles] == [pytest.approx([0.2]), pytest.approx([0.15])] + [pytest.approx([0.1])] * 2
    assert [c[1] for c in cycles] == pytest.approx([0.3, 0.225, 0.15, 0.15])
    used.clear()
    plain: list = []
    off = methods.make_method("tatd_her", settings)
    off.train("A1", Budget(600, 300), 0, on_checkpoint=lambda s, p, e: plain.append(e))
    assert "noise_eps" not in plain[-1] and "random_eps" not in plain[-1]
    assert {round(u[0][0], 6) for u in used} == {0.2}
    assert {u[1] for u in used} == {0.3}
    with pytest.raises(ValueError, match="explore_delta follows a curriculum"):
        methods.make_method("her", {**TINY_HER, "explore_delta": True}).train("FetchPush-v4", Budget(300, 150), 0)


def test_smooth_delta_scales_the_critic_target_s_smoothing_with_delta_and_leaves_exploration_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Through the method, delta 1 -> 0.75 -> 0.5 m by the success rule: each cycle's updates smooth the
    target action with target_noise times delta / D_k0, as the checkpoints' extras report, while the
    exploration keeps its configured scale; without target_noise the lever is refused."""
    from methods.core import HerDDPG

    used: list = []
    target_action = HerDDPG.target_action

    def spy(self: Any, next_obs: Any) -> Any:
        used.append(self.target_policy_noise)
        return target_action(self, next_obs)

    monkeypatch.setattr(HerDDPG, "target_action", spy)
    settings = {
        **TINY_HER,
        "n_envs": 2,
        "stages": ["A1"],
        "delta_start": 1.0,
        "delta_end": 0.5,
        "delta_rule": "success",
    }
    settings |= {"delta_rungs": 2, "delta_window": 1, "delta_level": 1.0, "twin_critics": True}
    settings |= {"target_noise": 0.2, "smooth_delta": True, "noise_eps": 0.2, "random_eps": 0.3}
    rows: list = []
    method = methods.make_method("tatd_her", settings)
    method.train("A1", Budget(1200, 300), 0, on_checkpoint=lambda s, p, e: rows.append(e))
    assert [r["delta"] for r in rows] == pytest.approx([1.0, 0.75, 0.5, 0.5])
    assert [r["target_noise"] for r in rows] == pytest.approx([0.2, 0.15, 0.1, 0.1])
    assert "noise_eps" not in rows[-1] and "random_eps" not in rows[-1]  # exploration is not scaled
    per_cycle = len(used) // 4
    assert per_cycle > 0 and [used[i * per_cycle] for i in range(4)] == pytest.approx([0.2, 0.15, 0.1, 0.1])
    with pytest.raises(ValueError, match="smooth_delta scales target_noise"):
        methods.make_method("tatd_her", {**settings, "target_noise": 0.0})


def test_reward_delta_pays_each_cube_on_t_once_delta_is_below_its_first_value() -> None:
    """The sampler's reward with ``reward_delta``: cube 1 placed and cube 2 not earns -1 (the sparse reward) on
    T at its first delta and on A2 at any, -0.5 (the per-cube one) on T below it; both placed earn 0, neither
    -1, everywhere; the lever is refused with another reward and off the two-cube tasks."""
    from types import SimpleNamespace

    from methods.her_family import lever_buffer_kwargs

    env = SimpleNamespace(task="T", delta=0.05)
    cfg = methods.HerConfig(reward_delta=True, stages=("A1", "A2", "T"), delta_start=0.05, delta_end=0.005)
    reward = lever_buffer_kwargs(cfg, env, cfg.delta_start, cfg.delta_end)["compute_reward"]
    goal = np.zeros((3, 6))
    achieved = np.array([[0.001, 0, 0, 0.2, 0, 0], [0.001, 0, 0, 0.001, 0, 0], [0.2, 0, 0, 0.2, 0, 0]])
    paid = {}
    for task, delta in (("T", 0.05), ("T", 0.045), ("T", 0.005), ("A2", 0.005)):
        env.task, env.delta = task, delta
        paid[task, delta] = reward(achieved, goal).tolist()
    assert paid == {
        ("T", 0.05): [-1.0, 0.0, -1.0],
        ("T", 0.045): [-0.5, 0.0, -1.0],
        ("T", 0.005): [-0.5, 0.0, -1.0],
        ("A2", 0.005): [-1.0, 0.0, -1.0],
    }
    assert "compute_reward" not in lever_buffer_kwargs(methods.HerConfig(), env, 0.05, 0.005)  # off: the env's own
    with pytest.raises(ValueError, match="reward_delta switches T from the sparse reward"):
        methods.make_method("tatd_her", {**TINY_HER, "reward_delta": True, "reward": "per_cube"})
    with pytest.raises(ValueError, match="reward_delta applies to the two-cube tasks only"):
        methods.make_method("her", {**TINY_HER, "reward_delta": True}).train("FetchPush-v4", Budget(300, 150), 0)


def test_reward_delta_final_pays_each_cube_on_t_only_at_the_last_delta() -> None:
    """With ``reward_delta_final`` the built model's sampler reward waits for delta's final value: cube 1
    placed and cube 2 not earns -1 on T at 5 and 1 cm and on A2 at 0.5 cm, -0.5 on T at 0.5 cm; a T whose delta
    never moves keeps the sparse reward; the option is refused without ``reward_delta``."""
    achieved = np.array([[0.001, 0, 0, 0.2, 0, 0], [0.001, 0, 0, 0.001, 0, 0]])
    goal = np.zeros((2, 6))

    def paid(start: float, points: tuple[tuple[str, float], ...]) -> list[list[float]]:
        settings = {**TINY_HER, "stages": ["A2", "T"], "delta_start": start, "delta_end": 0.005}
        method = methods.make_method("tatd_her", {**settings, "reward_delta": True, "reward_delta_final": True})
        model, _ = method.build("T", Budget(600, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
        env = model.env.envs[0].unwrapped
        out = []
        for task, delta in points:
            env.task, env.delta = task, delta
            out.append(model.replay_buffer.compute_reward(achieved, goal).tolist())
        return out

    points = (("T", 0.05), ("T", 0.01), ("T", 0.005), ("A2", 0.005))
    assert paid(0.05, points) == [[-1.0, 0.0], [-1.0, 0.0], [-0.5, 0.0], [-1.0, 0.0]]
    assert paid(0.005, (("T", 0.005),)) == [[-1.0, 0.0]]  # no curriculum: delta never moves, nothing switches
    with pytest.raises(ValueError, match="reward_delta_final moves reward_delta's switch"):
        methods.HerConfig(reward_delta_final=True)


def test_twin_delta_takes_the_critics_minimum_on_t_once_delta_tightens_and_the_mean_elsewhere(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Through the method, delta 1 -> 0.75 -> 0.5 m by the success rule: on T the first cycles' targets are the
    target critics' mean, every later one's their minimum, as the checkpoints' extras report; on A1 the same
    schedule keeps the mean; the lever is refused without the mean to start from, and without a curriculum."""
    from methods.core import HerDDPG

    used: list = []
    target_value = HerDDPG.critic_target_value

    def spy(self: Any, batch: Any) -> Any:
        used.append(self.twin_target)
        return target_value(self, batch)

    monkeypatch.setattr(HerDDPG, "critic_target_value", spy)
    settings = {**TINY_HER, "n_envs": 2, "delta_start": 1.0, "delta_end": 0.5, "delta_rule": "success"}
    settings |= {"delta_rungs": 2, "delta_window": 1, "delta_level": 1.0}
    settings |= {"twin_critics": True, "twin_target": "mean", "twin_delta": True}
    for task, expected in (("T", ["mean", "min", "min", "min"]), ("A1", ["mean"] * 4)):
        used.clear()
        rows: list = []
        method = methods.make_method("tatd_her", {**settings, "stages": [task]})
        method.train(task, Budget(1200, 300), 0, on_checkpoint=lambda s, p, e, out=rows: out.append(e))  # type: ignore[misc]
        assert [r["delta"] for r in rows] == pytest.approx([1.0, 0.75, 0.5, 0.5]), task
        assert [r["twin_min"] for r in rows] == [float(e == "min") for e in expected], task
        per_cycle = len(used) // 4
        assert per_cycle > 0 and used == [e for e in expected for _ in range(per_cycle)], task  # every update
    with pytest.raises(ValueError, match="twin_delta switches T from the critics' mean"):
        methods.make_method("tatd_her", {**settings, "twin_target": "min"})
    with pytest.raises(ValueError, match="twin_delta follows a curriculum"):
        her = {**TINY_HER, "twin_critics": True, "twin_target": "mean", "twin_delta": True}
        methods.make_method("her", her).train("FetchPush-v4", Budget(300, 150), 0)


def test_action_l2_final_changes_the_actor_s_penalty_on_the_last_stage_at_its_last_delta_only(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Through the method, delta 1 -> 0.75 -> 0.5 m by the success rule in each of A1 and T: every update of T's
    cycles at 0.5 m uses the final penalty, every other update (A1's at 0.5 m included) the usual one; a step
    back up restores the usual one; without a curriculum it is refused, and a negative one too."""
    from methods.core import HerDDPG
    from methods.curriculum import Curriculum, Stage, SuccessRule

    used: list = []
    update = HerDDPG.update

    def spy(self: Any, batch: Any) -> Any:
        used.append(self.action_l2)
        return update(self, batch)

    monkeypatch.setattr(HerDDPG, "update", spy)
    settings = {**TINY_HER, "n_envs": 2, "delta_start": 1.0, "delta_end": 0.5, "delta_rule": "success"}
    settings |= {"delta_rungs": 2, "delta_window": 1, "delta_level": 1.0, "action_l2": 0.8, "action_l2_final": 0.05}
    rows: list = []
    method = methods.make_method("tatd_her", {**settings, "stages": ["A1", "T"]})
    budget = Budget(2400, 300, {"A1": 1200, "T": 1200})
    method.train("T", budget, 0, on_checkpoint=lambda s, p, e, out=rows: out.append(e))  # type: ignore[misc]
    assert [(r["stage"], r["delta"]) for r in rows] == [(t, d) for t in ("A1", "T") for d in (1.0, 0.75, 0.5, 0.5)]
    per_cycle = len(used) // 8
    expected = [0.8] * 6 + [0.05] * 2  # A1's four cycles and T's first two, then T at its last delta
    assert per_cycle > 0 and used == [e for e in expected for _ in range(per_cycle)]

    cur = Curriculum([Stage("T", 10_000, 0)], 1.0, 0.5, None, SuccessRule(0.5, 1, 4, "evaluation", back_level=0.5))
    cur.observe({"success_delta_stage": 1.0, "success_5cm_stage": 1.0})
    assert cur.at_final_delta
    cur.observe({"success_delta_stage": 1.0, "success_5cm_stage": 0.0})  # back up a rung
    assert not cur.at_final_delta
    with pytest.raises(ValueError, match="action_l2_final follows a curriculum"):
        methods.make_method("her", {**TINY_HER, "action_l2_final": 0.1}).train("FetchPush-v4", Budget(300, 150), 0)
    with pytest.raises(ValueError, match="action_l2_final must be >= 0"):
        methods.HerConfig(action_l2_final=-0.1)


def test_hold_probe_a_held_cube_stays_up_without_noise_and_falls_under_random_actions(tmp_path: Path) -> None:
    """`tatd probe hold`: with no exploration the grasped, lifted cube stays up the whole window; with a
    random action every step it falls within it, unless the random actions keep the grip (then the arm's
    random moves do not shake it loose); a bad count writes nothing."""
    from protocols import cli, probes

    table = probes.hold(((0.0, 0.0, False), (1.0, 0.0, False), (1.0, 0.0, True)), episodes=3, steps=30)
    assert list(table["held_all_steps"]) == [1.0, 0.0, 1.0] and table["median_steps_held"][1] < 30
    out = tmp_path / "hold.csv"
    assert cli.main(["probe", "hold", "--out", str(out), "--episodes", "0"]) == 2 and not out.exists()


@pytest.mark.parametrize("keeps_grip", [False, True])
def test_random_keeps_grip_replaces_the_arm_s_part_of_a_random_action_only(keeps_grip: bool) -> None:
    """With every action random (random_eps 1, no Gaussian noise): the arm's dimensions are uniform draws,
    and the gripper's is the policy's own command only with ``random_keeps_grip``."""
    settings = {**TINY_HER, "random_eps": 1.0, "noise_eps": 0.0, "random_keeps_grip": keeps_grip}
    model: Any = methods.make_method("her", settings).build("FetchPush-v4", Budget(300, 150), 0, None)[0]  # type: ignore[attr-defined]
    model._last_obs = model.env.reset()
    policy_grip, arm, grip = [], [], []
    for _ in range(40):
        own = model.policy.scale_action(model.predict(model._last_obs, deterministic=True)[0])
        _, buffer_action = model._sample_action(0, model.action_noise, 1)
        policy_grip.append(own[0, 3])
        arm.append(buffer_action[0, :3] - own[0, :3])
        grip.append(buffer_action[0, 3])
    assert np.abs(np.array(arm)).max() > 0.5  # the arm's part is random either way
    assert np.allclose(grip, policy_grip) == keeps_grip


def _batch(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v)[None] for k, v in obs.items()}


def test_held_for_air_picks_a_held_cube_whose_target_is_in_the_air_only() -> None:
    for task, air in (("T", True), ("A2", False)):  # cube 2 held: bound for the air on T, for the table on A2
        env = TwoCubeEnv(task=task)
        obs, _ = env.reset(seed=3)
        table = env.height_offset
        assert not held_for_air(_batch(obs), table)  # nothing held at a reset
        env.grasp(1)
        obs = env._get_obs()
        assert held_for_air(_batch(obs), table) == air
        for _ in range(10):  # fingers open: dropped, and no longer held
            obs, *_ = env.step(np.array([0.0, 0.0, 0.0, 1.0]))
        assert not held_for_air(_batch(obs), table)
        env.close()


@pytest.mark.parametrize("hold_air", [0.0, 1.0])
def test_hold_air_closes_the_exploration_s_fingers_on_a_cube_bound_for_the_air(hold_air: float) -> None:
    """Every T episode starts with cube 2 held (grasped_start 1), every action random with its gripper's part
    uniform (random_eps 1): with ``hold_air`` the gripper's command is "closed" while the cube is held, so the
    cube stays in the gripper; without it the random commands open the fingers and drop it."""
    model = _grasped_model(hold_air)
    held, grips, _ = _explore(model, 20)
    assert held[0].all()  # the grasped starts
    assert np.all(grips[held] == -1.0) == bool(hold_air)
    assert held[-1].all() == bool(hold_air)  # kept all 20 steps, or dropped


def test_hold_air_acts_in_a_share_of_the_episodes_drawn_at_each_episode_start() -> None:
    """With ``hold_air`` 0.5 over 8 sub-envs and 4 episodes: in some episodes the held cube's grip is closed at
    every step, in the others it is the random command; which, is fixed within an episode and drawn anew at
    the next."""
    model = _grasped_model(0.5)
    steps = envs.episode_steps("T")
    held, grips, starts = _explore(model, 4 * steps)
    closed = np.where(held, grips == -1.0, True)
    kept = cast(np.ndarray, closed.reshape(4, steps, -1).all(axis=1))  # (episode, sub-env): closed at every held step
    assert 0 < kept.sum() < kept.size
    assert (held.reshape(4, steps, -1)[:, 0] & ~kept).any()  # an episode held at its start whose grip is random
    assert not np.array_equal(kept[0], kept[1]) or not np.array_equal(kept[1], kept[2])  # redrawn
    assert starts == [0, steps, 2 * steps, 3 * steps]


def test_a_per_episode_draw_clears_the_flag_of_an_episode_its_condition_does_not_pick() -> None:
    """``hold_share`` and ``relay_share``'s draw at episode starts (share 1): a picked sub-env is flagged, a
    starting one that is not picked is cleared whatever its last episode drew, one not starting keeps its flag."""
    before = np.array([True, True, True, False])
    starting = np.array([True, True, False, False])
    needed = lambda obs: np.array([True, False, False, True])  # noqa: E731
    flags = HerDDPG._draw(before, needed, 1.0, None, starting)
    assert flags.tolist() == [True, False, True, False]
    assert HerDDPG._draw(before, None, 1.0, None, starting).tolist() == [True, True, True, False]


def _grasped_model(hold_air: float) -> Any:
    settings = {**TINY_HER, "random_eps": 1.0, "grasped_start": 1.0, "hold_air": hold_air}
    model: Any = methods.make_method("her", settings).build("T", Budget(300, 150), 0, None)[0]  # type: ignore[attr-defined]
    return model


def _explore(model: Any, steps: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """``steps`` exploration steps as training takes them (the transition stored, so episodes that end are
    redrawn): per step and sub-env whether a cube bound for the air is held, and the gripper command; and
    the steps where episodes began."""
    model._last_obs = model.env.reset()
    table = model.env.envs[0].unwrapped.height_offset
    held, grips, starts = [], [], [0]
    for t in range(steps):
        held.append(held_for_air(model._last_obs, table))
        action, buffer_action = model._sample_action(0, model.action_noise, model.n_envs)
        grips.append(buffer_action[:, 3])
        new_obs, rewards, dones, infos = model.env.step(action)
        model._store_transition(model.replay_buffer, buffer_action, new_obs, rewards, dones, infos)  # sets _last_obs
        if dones.all() and t + 1 < steps:
            starts.append(t + 1)
    return np.array(held), np.array(grips), starts


def _greedy_rows(greedy_share: float, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """HER on FetchPush with 4 sub-envs, every exploration action random (random_eps 1) and noisy, for
    ``episodes`` episodes as training takes them: per step and sub-env, whether the stored action is the
    policy's own; and the actions."""
    settings = {**TINY_HER, "n_envs": 4, "random_eps": 1.0, "greedy_share": greedy_share}
    model: Any = methods.make_method("her", settings).build("FetchPush-v4", Budget(300, 150), 0, None)[0]  # type: ignore[attr-defined]
    model._last_obs = model.env.reset()
    own_rows, actions = [], []
    for _ in range(episodes * 50):  # FetchPush: 50 steps an episode
        own = model.policy.scale_action(model.predict(model._last_obs, deterministic=True)[0])
        action, buffer_action = model._sample_action(0, model.action_noise, model.n_envs)
        assert np.allclose(action, model.policy.unscale_action(buffer_action))  # what acts is what is stored
        own_rows.append(np.isclose(buffer_action, own).all(axis=1))
        actions.append(buffer_action)
        new_obs, rewards, dones, infos = model.env.step(action)
        model._store_transition(model.replay_buffer, buffer_action, new_obs, rewards, dones, infos)
    return np.array(own_rows), np.array(actions)


@pytest.mark.parametrize("greedy_share", [0.0, 1.0])
def test_greedy_share_stores_the_policy_s_own_actions_in_its_episodes(greedy_share: float) -> None:
    """With every exploration action random, a greedy episode's actions are the deterministic policy's at every
    step; without the lever no action is."""
    own, _ = _greedy_rows(greedy_share, 1)
    assert own.all() if greedy_share else not own.any()


def test_greedy_share_draws_each_sub_env_s_episode_anew_at_its_start() -> None:
    """With ``greedy_share`` 0.5 over 4 sub-envs and 6 episodes: an episode is greedy at every step or at none,
    some are and some are not, and which is drawn anew at each episode start."""
    own, _ = _greedy_rows(0.5, 6)
    by_episode = own.reshape(6, 50, 4)
    greedy = cast(np.ndarray, by_episode.all(axis=1))  # (episode, sub-env)
    assert np.array_equal(greedy, by_episode.any(axis=1))  # all or nothing within an episode
    assert 0 < greedy.sum() < greedy.size
    assert len({tuple(row) for row in greedy}) > 1  # redrawn


@pytest.mark.parametrize("greedy_share", [0.0, 0.5])
def test_greedy_share_draws_once_per_episode_start_and_never_when_off(
    greedy_share: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """NumPy's uniform draws over 2 episodes of 4 sub-envs: HER's random actions take two a step; the lever adds
    one at the first action and one at each step where episodes end, and none at all at 0 (so the random stream
    of every trial without it is as before)."""
    calls = []
    uniform = np.random.uniform

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return uniform(*args, **kwargs)

    monkeypatch.setattr(np.random, "uniform", counted)
    _greedy_rows(greedy_share, 2)
    assert len(calls) == 2 * 100 + (1 + 2 if greedy_share else 0)


def test_a_protocol_run_with_explore_delta_stores_the_exploration_in_its_evals(tmp_path: Path) -> None:
    """Through the runner (the real methods): the exploration each checkpoint's cycles acted with is a column
    of the trial's evals.csv, delta 1 -> 0.5 m by the success rule; a run without the lever leaves it empty."""
    from protocols import cli, store

    tiny = "\n".join(f"{k} = {v}" for k, v in TINY_HER.items())
    lever = 'stages = ["A1"]\ndelta_start = 1.0\ndelta_end = 0.5\ndelta_rule = "success"\ndelta_rungs = 2\n'
    lever += "delta_window = 1\ndelta_level = 1.0\n"
    path = tmp_path / "p.toml"
    path.write_text(
        'name = "p"\ntask = "A1"\nseeds = [0]\n[budget]\ntotal_steps = 600\n[eval]\ninterval = 150\nepisodes = 1\n'
        'task = "A1"\n'
        f'[methods.on]\nmethod = "tatd_her"\n{tiny}\n{lever}explore_delta = true\n'
        f'[methods.off]\nmethod = "tatd_her"\n{tiny}\n{lever}'
    )
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--workers", "1", "--yes"]) == 0
    on = store.read_evals(out / "on/seed-0/evals.csv")
    assert [float(r["noise_eps"]) for r in on] == pytest.approx([0.2, 0.15, 0.1, 0.1])
    assert [float(r["random_eps"]) for r in on] == pytest.approx([0.3, 0.225, 0.15, 0.15])
    assert {r["noise_eps"] for r in store.read_evals(out / "off/seed-0/evals.csv")} == {""}


@pytest.mark.parametrize("lever", ["hold_air", "relay_share"])
def test_a_lever_for_air_targets_draws_nothing_where_no_target_is_in_the_air(lever: str) -> None:
    """On A1 and A2 (table targets) ``hold_air`` and ``relay_share`` never act, and take no random numbers
    either: a seed's exploration there is the same with the lever as without it, so a curriculum's stages before
    T are unchanged. On T (air targets) it draws, so the stream moves on."""

    def explore(task: str, share: float) -> tuple[np.ndarray, Any]:
        settings = {**TINY_HER, "random_eps": 0.5, lever: share}
        model: Any = methods.make_method("her", settings).build(task, Budget(300, 150), 0, None)[0]  # type: ignore[attr-defined]
        np.random.seed(0)
        _, grips, _ = _explore(model, 2 * envs.episode_steps(task))
        _, keys, position, *_ = cast("tuple[str, np.ndarray, int, int, float]", np.random.get_state())
        return grips, (keys.tolist(), position)

    for task in ("A1", "A2"):
        (grips_on, rng_on), (grips_off, rng_off) = explore(task, 0.5), explore(task, 0.0)
        assert np.array_equal(grips_on, grips_off) and rng_on == rng_off
    assert explore("T", 0.5)[1] != explore("T", 0.0)[1]


def test_an_air_cap_bounds_t_s_air_targets_and_at_its_default_t_draws_as_before() -> None:
    capped, plain, own = TwoCubeEnv(task="T"), TwoCubeEnv(task="T"), TwoCubeEnv(task="T")
    capped.set_air_cap(0.08)
    own.set_air_cap(own.air_cap)  # the default cap, set: the same draws
    heights, before = [], []
    for seed in range(20):
        heights.append(capped.reset(seed=seed)[0]["desired_goal"][5] - capped.height_offset)
        before.append(plain.reset(seed=seed)[0]["desired_goal"][5])
        assert own.reset(seed=seed)[0]["desired_goal"][5] == before[-1]
    assert 0.05 <= min(heights) and max(heights) <= 0.08 and max(before) - plain.height_offset > 0.08
    with pytest.raises(ValueError, match="air cap must lie within"):
        capped.set_air_cap(0.02)


def test_air_ramp_raises_the_cap_of_t_s_training_targets_linearly_then_holds_it() -> None:
    """HER on T (no curriculum: the ramp counts from the run's start), one 150-step episode a cycle: the cap set
    at each cycle start rises from 5 cm to 30 cm over 600 steps; each checkpoint reports the last one set, and the
    training env draws its targets under it."""
    from methods.base import Budget

    caps: list[float] = []
    method = methods.make_method("her", {**TINY_HER, "air_ramp": 600, "air_ramp_start": 0.05})
    method.train("T", Budget(900, 300), 0, on_checkpoint=lambda step, policy, extras: caps.append(extras["air_cap"]))
    assert caps == pytest.approx([0.05 + 0.25 * 150 / 600, 0.05 + 0.25 * 450 / 600, 0.30])
    model: Any = method.model  # type: ignore[attr-defined]
    assert model.env.get_attr("air_cap") == [pytest.approx(0.30)]
    table = model.env.envs[0].unwrapped.height_offset
    heights = model.replay_buffer.observations["desired_goal"][::150, 0, 5] - table  # each episode's target
    # the first two episodes are drawn under the start's cap (the run's first reset, then cycle 1's), the third
    # under the cap set at cycle 2's start (step 150), and so on: a cap applies from the next cycle on
    assert heights[:2] == pytest.approx([0.05, 0.05]) and heights[2] <= 0.05 + 0.25 * 150 / 600 + 1e-9


def test_a_curriculum_s_switch_draws_the_hold_share_again_for_the_new_episodes() -> None:
    """At a stage switch the curriculum resets the envs outside SB3's loop (``episodes_restarted``): the next
    action draws ``hold_air``'s share for every sub-env from the new episodes' first observation."""
    model = _grasped_model(1.0)
    model._last_obs = model.env.reset()
    model._hold_episodes = np.zeros(model.n_envs, dtype=bool)  # drawn for A2 episodes: never held
    model.episodes_restarted()
    model._sample_action(0, model.action_noise, model.n_envs)
    assert model._hold_episodes.all()  # share 1, T targets: held in every sub-env's episode


def _placed_batch(task: str, air_relabel: float, **levers: Any) -> tuple[Any, float, float]:
    """A 2000-sample batch of one episode with both cubes on their table targets (every goal met), the
    training env's air cap at 12 cm; with the table's height and the next draw of NumPy's global state."""
    settings = {**TINY_HER, "stages": [task], "air_relabel": air_relabel, "her_k": 0, **levers}
    method = methods.make_method("tatd_her", settings)
    model, _ = method.build(task, Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
    env = model.env.envs[0].unwrapped
    env.set_air_cap(0.12)  # the bound is read at sample time (air_ramp's schedule)
    target = np.array([1.3, 0.7, env.height_offset, 1.2, 0.9, env.height_offset])
    model.replay_buffer.add_episode(
        {
            "obs": np.zeros((H + 1, envs.OBS_DIM)),
            "achieved_goal": np.repeat(target[None], H + 1, 0),
            "desired_goal": np.repeat(target[None], H + 1, 0),
            "actions": np.zeros((H, 4)),
            "rewards": np.zeros(H),
        }
    )
    np.random.seed(3)
    batch = model.replay_buffer.sample(2000)
    return batch, env.height_offset, np.random.random_sample()


@pytest.mark.parametrize("task", ["A2", "T"])
def test_air_relabel_redraws_a_share_of_cube_2_s_target_heights_on_t_only_within_the_cap(task: str) -> None:
    """On T about half the samples get cube 2's target at a fresh height within the env's current cap (x, y and
    cube 1's slice kept, the next observation's goal the same), and only those are unmet; A2's batches are the
    lever's off batches, drawn with the same random numbers."""
    batch, table, after = _placed_batch(task, 0.5)
    goal = batch.observations["desired_goal"].numpy()
    np.testing.assert_array_equal(goal, batch.next_observations["desired_goal"].numpy())
    np.testing.assert_allclose(goal[:, :5], np.repeat([[1.3, 0.7, table, 1.2, 0.9]], 2000, 0), atol=1e-6)
    redrawn = goal[:, 5] > table + 1e-6
    rewards = batch.rewards.numpy()[:, 0]
    if task == "A2":
        off, _, after_off = _placed_batch(task, 0.0)
        np.testing.assert_array_equal(goal, off.observations["desired_goal"].numpy())
        assert not redrawn.any() and np.all(rewards == 0) and after == after_off
        return
    assert 0.45 < redrawn.mean() < 0.55
    height = goal[redrawn, 5] - table
    assert height.min() >= AIR_HEIGHT[0] - 1e-6 and height.max() <= 0.12 + 1e-6
    assert np.all(rewards[redrawn] == -1) and np.all(rewards[~redrawn] == 0)


def test_air_relabel_redraws_before_the_swap_and_on_relabelled_samples_too() -> None:
    """Every sample swapped and 80% relabelled (HER's k = 4): the redrawn height is cube 2's, so the swap carries
    it to cube 1's slot, in about half the samples, relabelled or not."""
    batch, table, _ = _placed_batch("T", 0.5, swap_cubes=1.0, her_k=4)
    goal = batch.observations["desired_goal"].numpy()
    np.testing.assert_allclose(goal[:, [0, 1, 3, 4, 5]], np.repeat([[1.2, 0.9, 1.3, 0.7, table]], 2000, 0), atol=1e-6)
    redrawn = goal[:, 2] > table + 1e-6
    assert 0.45 < redrawn[:1600].mean() < 0.55 and 0.4 < redrawn[1600:].mean() < 0.6  # relabelled / real rows
    assert np.all(batch.rewards.numpy()[redrawn] == -1) and np.all(batch.rewards.numpy()[~redrawn] == 0)


def _one(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v)[None].copy() for k, v in obs.items()}


def test_relay_goals_bring_cube_2_s_target_down_to_the_table_at_t_s_handover_only() -> None:
    """A relay acts where cube 1 lies on its target and cube 2 rests on the table for an air target: its goal
    puts cube 2's target on the table under the real one (A2's kind of goal), the rest of the goal kept. Not
    before cube 1 is placed, nor once cube 2 is lifted, held or under its target, nor for a target on the table."""
    env = TwoCubeEnv(task="T", layout="fetch")
    table = env.height_offset
    for seed in range(20):  # a layout where cube 1's target lies clear of cube 2
        start = _one(env.reset(seed=seed)[0])
        if env.place_on_target(0):
            break
    placed = _one(env._get_obs())
    rows, goals = relay_goals(placed, table)
    assert rows.tolist() == [True] and goals[0, 5] == table
    assert np.array_equal(goals[0, :5], placed["desired_goal"][0, :5]) and placed["desired_goal"][0, 5] > table
    assert relay_goals(start, table)[0].tolist() == [False]  # cube 1 not placed yet
    lifted = {**placed, "observation": placed["observation"].copy()}
    lifted["observation"][0, OBS_CUBE2_POS.start + 2] += 0.03
    held = {**placed, "observation": placed["observation"].copy()}
    held["observation"][0, OBS_CUBE2_REL_POS] = 0.0
    held["observation"][0, OBS_GRIPPER_STATE] = 0.025  # fingers closed on a 5 cm cube
    on_table = {**placed, "desired_goal": placed["desired_goal"].copy()}
    on_table["desired_goal"][0, 5] = table
    under = {**placed, "observation": placed["observation"].copy()}  # pushed under its target: the relay is done
    under["observation"][0, OBS_CUBE2_POS.start : OBS_CUBE2_POS.start + 2] = placed["desired_goal"][0, 3:5] + 0.01
    for obs in (lifted, held, on_table, under):
        rows, goals = relay_goals(obs, table)
        assert rows.tolist() == [False] and np.array_equal(goals, obs["desired_goal"])


@pytest.mark.parametrize("relay_share", [0.0, 1.0])
def test_relay_share_explores_with_the_policy_for_the_relayed_goal_and_stores_the_real_one(relay_share: float) -> None:
    """On T with no noise and no random actions: in a sub-env at the handover the exploration action is the
    policy's for the relayed goal (and without the lever its own), elsewhere its own; the observation the
    transition stores keeps the real goal."""
    settings = {**TINY_HER, "n_envs": 2, "stages": ["T"], "random_eps": 0.0, "relay_share": relay_share}
    model: Any = methods.make_method("tatd_her", settings).build("T", Budget(300, 150), 0, None)[0]  # type: ignore[attr-defined]
    table = model.env.envs[0].unwrapped.height_offset
    real = model.env.reset()
    real["observation"][0, 3:6] = real["desired_goal"][0, :3]  # sub-env 0: cube 1 on its target
    model._last_obs = real
    relayed = {**real, "desired_goal": real["desired_goal"].copy()}
    relayed["desired_goal"][0, 5] = table
    own = model.policy.scale_action(model.predict(real, deterministic=True)[0])
    for_relay = model.policy.scale_action(model.predict(relayed, deterministic=True)[0])
    assert not np.allclose(own[0], for_relay[0])
    _, buffer_action = model._sample_action(0, None, model.n_envs)
    np.testing.assert_allclose(buffer_action[0], for_relay[0] if relay_share else own[0], atol=1e-6)
    np.testing.assert_allclose(buffer_action[1:], own[1:], atol=1e-6)
    assert model._last_obs is real and real["desired_goal"][0, 5] > table
