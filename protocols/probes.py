"""Probes of trained policies: runner commands that run a stored policy and store what they saw beside it,
so that the report only reads (``tatd probe ...``).

- ``tatd probe film STORE``: frames of the best finished TATD-HER trial's policy on its evaluation task,
  stored as ``filmstrip.npz`` in its trial folder; the report shows them (cf. Fig. 1(b)).
- ``tatd probe episodes ENV FOLDER``: one row per evaluation episode of a Fetch policy (``episodes.csv``).
- ``tatd probe cubes FOLDER...``: a two-cube policy on A1, A2 and T goals, placed starts and a held cube 2
  (``probe.csv``); saved states (stage snapshots) with ``--protocol P --arm A --out CSV``.
- ``tatd probe goals STATE... --out CSV``: how T's air targets normalise under saved states' goal statistics.
- ``tatd probe hold --out CSV``: how long a cube held in the air survives the core's exploration noise.
- ``tatd probe rewards PROTOCOL ARM STATE... --out CSV``: which replayed samples the training sampler rewards,
  at several deltas, on saved states' buffers.
- ``tatd probe carry PROTOCOL ARM STATE... --out CSV``: how saved states' critics value a scripted carry of a
  held cube to the air against the policy's own actions, and what each earns.
- ``tatd probe place FOLDER --out CSV``: how a two-cube policy's T episodes bring each cube to its target.
- ``tatd probe handover FOLDER --out CSV``: whether the T episodes that never move cube 2 are stuck at a fixed
  point a short lift of the gripper leaves.

Rendering runs in its own process (``python -m protocols.probes``) so that the renderer is chosen before
MuJoCo is imported (``MUJOCO_GL=egl``, ``PYOPENGL_PLATFORM=egl`` unless set) and so that a renderer that
crashes or hangs costs a note, not the command.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from protocols import store
from protocols.argtypes import count, natural
from protocols.spec import EvalSpec

FILMSTRIP_FILE, EPISODES_FILE, CUBES_FILE = store.FILMSTRIP_FILE, store.EPISODES_FILE, store.CUBES_FILE
FRAMES = 6
"""Frames kept for the strip."""
TIMEOUT_S = 180
"""Longest the rendering child may take."""
EVAL_SEED = EvalSpec.seed
"""The protocols' first evaluation seed, where a probe of saved states draws T's targets from."""
FILMED = "tatd_her"
"""The method whose policy the report's filmstrip shows."""


def film_trial(folder: Path, frames: int = FRAMES) -> str:
    """Render ``frames`` frames of the policy of the finished trial in ``folder`` on one episode of its
    evaluation task (its first evaluation seed) and store them in ``folder/filmstrip.npz``; returns what was
    done, or why the renderer did nothing (then nothing is written).

    :raises ValueError: when ``folder`` holds no finished trial with a policy file.
    :raises FileNotFoundError: when its record names a policy file that is not there."""
    record = store.read_json(folder / store.TRIAL_FILE) or {}
    policy_file, policy_class = record.get("policy_file"), record.get("policy_class")
    if record.get("status") != "done" or not policy_file or not policy_class:
        raise ValueError(f"no filmstrip: {folder} holds no finished trial with a policy file")
    if not (folder / str(policy_file)).is_file():
        raise FileNotFoundError(f"no filmstrip: {folder}: no policy file ({policy_file})")
    evaluation = record.get("settings", {}).get("eval", {})
    env_id, seed = str(evaluation.get("task", "T")), int(evaluation.get("seed", 0))
    env = {**os.environ}
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    with tempfile.TemporaryDirectory(prefix="tatd-film-") as scratch:
        out = Path(scratch) / FILMSTRIP_FILE
        command = [
            sys.executable, "-m", "protocols.probes", str(policy_class), str(folder / policy_file), env_id,
            str(seed), str(frames), str(out),
        ]  # fmt: skip
        try:
            done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return f"no filmstrip: rendering took over {TIMEOUT_S} s"
        if done.returncode != 0 or not out.exists():
            lines = (done.stderr or done.stdout).strip().splitlines()
            return f"no filmstrip: no renderer ({lines[-1] if lines else f'exit code {done.returncode}'})"
        note = f"{folder.parent.name} {folder.name} on {env_id}, episode seed {seed}"
        with np.load(out) as data:
            payload = {"frames": data["frames"], "steps": data["steps"], "note": np.array(note)}
        tmp = folder / f".{FILMSTRIP_FILE}.tmp"
        with tmp.open("wb") as f:
            np.savez_compressed(f, **payload)
        os.replace(tmp, folder / FILMSTRIP_FILE)
    return f"filmstrip of {note}: {folder / FILMSTRIP_FILE}"


def film_store(root: Path, method: str = FILMED) -> str:
    """:func:`film_trial` on the best finished trial of ``method`` with a policy file in the store ``root``
    (highest final success, then lowest seed): the one the report shows."""
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such results folder")
    best = store.filmed_trial(root, method)
    if isinstance(best, str):
        raise ValueError(f"no filmstrip: {best} in {root}")
    return film_trial(best.path)


def _pick(count: int, n: int) -> np.ndarray:
    """``n`` evenly spaced indices of ``count`` frames, first and last included."""
    return np.linspace(0, count - 1, num=min(n, count)).round().astype(int)


def _load_policy(policy_class: str, policy_file: Path) -> Any:
    module_name, _, qualname = policy_class.partition(":")
    cls: Any = importlib.import_module(module_name)
    for part in qualname.split("."):
        cls = getattr(cls, part)
    return cls.load(policy_file)


def _render_child(argv: list[str]) -> int:
    """Child: load the policy, run one episode with ``rgb_array`` rendering, save the frames."""
    parser = argparse.ArgumentParser(prog="python -m protocols.probes")
    for name in ("policy_class", "policy_file", "env_id"):
        parser.add_argument(name)
    parser.add_argument("seed", type=int)
    parser.add_argument("frames", type=int)
    parser.add_argument("out")
    args = parser.parse_args(argv)
    policy = _load_policy(args.policy_class, Path(args.policy_file))
    from envs import render_frames
    from protocols.evaluation import make_env

    try:
        env = make_env(args.env_id, render_mode="rgb_array")
    except TypeError:
        env = make_env(args.env_id)
    frames = render_frames(env, lambda obs: np.asarray(policy.act(obs, deterministic=True)), args.seed, every=1)
    index = _pick(len(frames), args.frames)
    np.savez(args.out, frames=np.stack([frames[i] for i in index]).astype(np.uint8), steps=index)
    return 0


def _policy_file(folder: Path) -> Path:
    """The policy of a trial folder (its ``trial.json``'s ``policy_file``) or of an old ``tatd train`` run
    folder (``policy.pt``)."""
    record = store.read_json(folder / store.TRIAL_FILE) or {}
    path = folder / str(record.get("policy_file") or "policy.pt")
    if not path.is_file():
        unfinished = " (an unfinished trial: probe its saved work/state with --protocol and --arm)"
        raise FileNotFoundError(
            f"{folder}: no policy file ({path.name}){unfinished if (folder / 'work').is_dir() else ''}"
        )
    return path


def _episode_seed(folder: Path, given: int | None) -> int:
    """The first episode seed a probe of ``folder``'s policy uses: ``given``, else the one its trial was
    scored with (``trial.json``'s ``eval.seed``), else the old ``tatd train`` runs' (``REFERENCE_EVAL``)."""
    from envs.seeds import REFERENCE_EVAL

    if given is not None:
        return given
    record = store.read_json(folder / store.TRIAL_FILE) or {}
    return int(record.get("settings", {}).get("eval", {}).get("seed", REFERENCE_EVAL))


def episodes(env_id: str, policy: Path | Any, n: int = 50, seed: int | None = None) -> Any:
    """One row per evaluation episode of a policy (or its saved file) on a gymnasium-robotics Fetch task
    (episodes seeded from ``seed``, default the reference runs' ``envs.seeds.REFERENCE_EVAL``): success at the
    last step, the goal's height above the object's start and its distance on the table, the final distance,
    and how far the object moved. Tells which goals fail."""
    import pandas as pd

    from envs.seeds import REFERENCE_EVAL
    from methods.policy import SB3Policy
    from protocols.evaluation import Evaluator

    evaluator = Evaluator(env_id)
    try:
        acting = SB3Policy.load(policy) if isinstance(policy, Path) else policy
        records = evaluator.episodes(acting, n, REFERENCE_EVAL if seed is None else seed)
    finally:
        evaluator.close()
    rows = []
    for i, e in enumerate(records):
        start, goal, end = e.first_obs["achieved_goal"], e.first_obs["desired_goal"], e.last_obs["achieved_goal"]
        rows.append(
            {
                "episode": i,
                "success": bool(e.success),
                "goal_height": float(goal[2] - start[2]),
                "goal_xy": float(np.linalg.norm(goal[:2] - start[:2])),
                "final_distance": float(np.linalg.norm(end - goal)),
                "moved": float(np.linalg.norm(end - start)),
            }
        )
    return pd.DataFrame(rows)


PROBES = (
    ("A1 goals", "A1", ""),
    ("A2 goals", "A2", ""),
    ("A2, cube 1 placed", "A2", "placed"),
    ("T goals", "T", ""),
    ("T, cube 1 placed", "T", "placed"),
    ("T, cube 2 held", "T", "held"),
    ("T, cube 1 placed, cube 2 held", "T", "placed, held"),
)
"""The probe's conditions: (name, task, start), the start "" (the standard reset), "placed" (cube 1 on its target,
``envs.levers.PlacedStart``), "held" (cube 2 in the closed gripper at the gripper's start, ``TwoCubeEnv.grasp``, as
``envs.levers.GraspedStart`` starts T) or both, as T's training draws them. The A2 and T episodes share cube layouts
and both targets' table positions: a T episode is its A2 twin with cube 2's target lifted into the air
(``envs.levers.AirTarget``), so A2 against T goals tells whether an air target for cube 2 alone changes what the
policy does with cube 1 (the A2 -> T switch), and the held starts whether the policy can carry a cube it holds to
the air, where T goals ask it to pick the cube up first (with cube 1 placed: all that is left to do). A1's episodes
are A1's own resets: cube 2's target is its start, and in about half of them the cubes and cube 1's target differ
from A2's (A1 keeps three points 8 cm apart, not four, so it accepts layouts A2 redraws)."""

NEAR = 0.05
"""Cube 2 counts as near its target at the end within 5 cm (the first delta of the curriculum)."""

AIR_SPLIT = 0.175
"""Height above the table (the middle of T's ``AIR_HEIGHT``, 5-30 cm) that splits cube 2's air targets into the
low and high halves of :func:`cubes`' ``near_low`` and ``near_high``."""


def _probe_env(task: str, start: str) -> Any:
    """The env of a :data:`PROBES` condition (``task`` ``"T"``: an A2 env whose every episode has cube 2's
    target lifted, ``envs.levers.AirTarget``; T's own reset measures its 8 cm rule on the lifted target, so it
    accepts layouts A2 redraws and the same seed gives other cubes in about half the episodes)."""
    from envs import make_env
    from envs.levers import AirTarget, GraspedStart, PlacedStart

    class HeldStart(GraspedStart):
        """T training's grasped start, on the probe's T (an A2 env under ``AirTarget``)."""

        tasks = ("A2",)

    env = AirTarget(make_env("A2"), 1.0) if task == "T" else make_env(task)
    env = PlacedStart(env, 1.0) if "placed" in start else env
    return HeldStart(env, 1.0) if "held" in start else env


def cubes(policy: Any, n: int = 50, seed: int | None = None) -> Any:
    """A two-cube policy on the episodes of :data:`PROBES`, through the evaluation routine, one row each:
    success at 0.5 cm, cube 1 on its target (< 0.5 cm) and held at the last step, cube 2's median final
    distance, share within 5 cm of its target (also among low and high air targets) and share moved. Tells
    whether a policy that leaves cube 1 off its target on A2 goals has lost the skill (it fails on A1 goals
    too) or withholds it when cube 2 has to move, whether it withholds it when cube 2's target is in the air
    (T goals), whether it can carry cube 2 to the air once it holds it, and to what height it picks cube 2.
    A diagnostic, never a score."""
    import pandas as pd

    from envs import NOMINAL_DELTA
    from envs.seeds import REFERENCE_EVAL
    from envs.two_cube import MOVED, held_cubes
    from protocols.evaluation import Evaluator

    probe_env = _probe_env("T", "")
    table = float(probe_env.unwrapped.height_offset)
    probe_env.close()
    rows = []
    for name, task, start in PROBES:
        evaluator = Evaluator(task, factory=lambda task, start=start: _probe_env(task, start))
        try:
            records = evaluator.episodes(policy, n, REFERENCE_EVAL if seed is None else seed)
        finally:
            evaluator.close()
        held = held_cubes(np.stack([e.last_obs["observation"] for e in records]))[:, 0]
        info = [e.last_info for e in records]
        rows.append(
            {
                "probe": name,
                "success": float(np.mean([e.success for e in records])),
                "cube1_placed": float(np.mean([i["dist_cube1"] < NOMINAL_DELTA for i in info])),
                "cube1_held": float(held.mean()),
                "dist_cube2": float(np.median([i["dist_cube2"] for i in info])),
                "cube2_near": float(np.mean([i["dist_cube2"] < NEAR for i in info])),
                "moved_cube2": float(np.mean([i["moved_cube2"] > MOVED for i in info])),
                **_near_by_height(records, table),
            }
        )
    return pd.DataFrame(rows)


def _near_by_height(records: Any, table: float) -> dict[str, float]:
    """Cube 2's share within :data:`NEAR` of its target among the episodes whose air target lies below / at or
    above :data:`AIR_SPLIT` over ``table`` (NaN where a condition has none there, e.g. table targets)."""
    from envs.two_cube import AIR

    height = np.array([e.last_obs["desired_goal"][5] for e in records]) - table
    near = np.array([e.last_info["dist_cube2"] < NEAR for e in records])
    air = height > AIR
    bands = {"near_low": air & (height < AIR_SPLIT), "near_high": air & (height >= AIR_SPLIT)}
    return {name: float(near[band].mean()) if band.any() else float("nan") for name, band in bands.items()}


def goal_inputs(sources: list[Path], n: int = 50, seed: int = EVAL_SEED, clip: float = 5.0) -> Any:
    """How the air targets of T's first ``n`` evaluation resets (seeds ``seed + i``) reach the networks
    under the goal statistics of each saved training state in ``sources``: one row per state with its step,
    the mean and std of goal 2's height, and the normalised height of the targets (min, median, max, and
    the share at the ``clip`` of ``norm_clip``). Issue #18's lever 4: a running normaliser that has seen
    only table goals would squash every air target into the clip. A diagnostic of inputs, never a score."""
    import pandas as pd

    from envs import make_env
    from methods import state

    saved = [(source, *state.saved_normalizer(source)) for source in sources]  # no state: raise before the env
    env = make_env("T")
    base: Any = env.unwrapped
    try:
        heights = np.array([env.reset(seed=seed + i)[0]["desired_goal"][5] for i in range(n)])
        table = float(base.height_offset)
    finally:
        env.close()
    rows = []
    for source, step, normalizer in saved:
        mean, std = float(normalizer.goal.mean[5]), float(normalizer.goal.std[5])
        z = (heights - mean) / std
        rows.append(
            {
                "state": str(source),
                "step": step,
                "goal_statistics": type(normalizer.goal).__name__,
                "goal2_z_mean_above_table": mean - table,
                "goal2_z_std": std,
                "air_target_height_median": float(np.median(heights - table)),
                "normalised_min": float(z.min()),
                "normalised_median": float(np.median(z)),
                "normalised_max": float(z.max()),
                "share_clipped": float(np.mean(z >= clip)),
            }
        )
    return pd.DataFrame(rows)


HOLD_EXPLORATION = (
    (0.3, 0.2, False),
    (0.3, 0.2, True),
    (0.0, 0.2, False),
    (0.0, 0.05, False),
    (0.03, 0.02, False),
    (0.03, 0.02, True),
)
"""(random_eps, noise_eps, random_keeps_grip) that ``tatd probe hold`` measures: HER's, and with random
actions that keep the grip; its noise alone; t_precision's quiet arm; HER's times 0.1 (``explore_delta`` at
0.5 cm), and that keeping the grip."""
HOLD_LIFT = 4
"""Steps of lifting (full speed up, fingers closed) before the hold is timed: 10-20 cm above the table."""
HOLD_DROP = 0.04
"""The held cube this far from the gripper's centre (its grip site) counts as dropped (m)."""


def hold(
    exploration: tuple[tuple[float, float, bool], ...] = HOLD_EXPLORATION,
    episodes: int = 20,
    steps: int = 50,
    seed: int = EVAL_SEED,
) -> Any:
    """How long cube 2, grasped (``TwoCubeEnv.grasp``) and lifted ``HOLD_LIFT`` steps, stays up under the
    core's exploration while the commanded action is "hold still, fingers closed": each step the command
    plus Gaussian noise of std ``noise_eps``, clipped, then the core's own random exploration
    (``methods.core.random_actions``, keeping the grip with ``random_keeps_grip``). One row per setting: the share of
    ``episodes`` that held the cube all ``steps`` steps, and the median steps held. Episodes use seeds
    ``seed + i`` for the layout and the noise, the same for every pair. A diagnostic of the env, not a score."""
    import pandas as pd

    from envs.two_cube import OBS_GRIP_POS, TwoCubeEnv
    from methods.core import random_actions

    hold_still = np.array([0.0, 0.0, 0.0, -1.0])
    lift = np.array([0.0, 0.0, 1.0, -1.0])
    rows = []
    for random_eps, noise_eps, keeps_grip in exploration:
        held = []
        for i in range(episodes):
            env = TwoCubeEnv(task="T")
            env.reset(seed=seed + i)
            env.grasp(1)
            rng = np.random.default_rng(seed + i)
            for _ in range(HOLD_LIFT):
                obs, *_ = env.step(lift)
            t = 0
            while t < steps:
                noisy = np.clip(hold_still + rng.normal(0.0, noise_eps, 4), -1.0, 1.0)[None]  # SB3's noise
                obs, *_ = env.step(random_actions(noisy, random_eps, keeps_grip, rng)[0])
                if np.linalg.norm(obs["achieved_goal"][3:6] - obs["observation"][OBS_GRIP_POS]) > HOLD_DROP:
                    break
                t += 1
            held.append(t)
            env.close()
        rows.append(
            {
                "random_eps": random_eps,
                "noise_eps": noise_eps,
                "random_keeps_grip": keeps_grip,
                "episodes": episodes,
                "steps": steps,
                "held_all_steps": float(np.mean(np.array(held) == steps)),
                "median_steps_held": float(np.median(held)),
            }
        )
    return pd.DataFrame(rows)


PLACE_NEAR = 0.01
"""A cube this close to its target counts as brought there (m): ``tatd probe place`` times its first arrival."""


def _trajectories(env: Any, kept: dict[int, list[np.ndarray]]) -> Any:
    """``env`` wrapped to keep each episode's achieved goals (both cubes), keyed by its reset seed."""
    import gymnasium as gym

    class Trajectories(gym.Wrapper):
        def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
            assert seed is not None, "the evaluation seeds every reset"
            obs, info = self.env.reset(seed=seed, options=options)
            kept[seed] = self.path = [np.array(obs["achieved_goal"])]
            return obs, info

        def step(self, action: Any) -> Any:
            out = self.env.step(action)
            self.path.append(np.array(out[0]["achieved_goal"]))
            return out

    return Trajectories(env)


def approach(path: np.ndarray, target: np.ndarray, near: float = PLACE_NEAR) -> dict[str, float]:
    """How one cube's positions ``path`` (steps, 3) came to ``target``: its final and closest distance, the
    first step within ``near`` (-1: never), and its ``drift``, how far it moved from where it came closest
    to where it ended. A pure function of the path."""
    dist = np.linalg.norm(path - target, axis=1)
    within = np.flatnonzero(dist < near)
    closest = int(np.argmin(dist))
    return {
        "final": float(dist[-1]),
        "closest": float(dist[closest]),
        "near_step": float(within[0]) if within.size else -1.0,
        "drift": float(np.linalg.norm(path[-1] - path[closest])),
    }


def placement(policy: Any, n: int = 50, seed: int = EVAL_SEED) -> Any:
    """How a two-cube policy's evaluation episodes on T (the runner's routine at the nominal 0.5 cm, seeds
    ``seed + i``) bring each cube to its target, one row per episode: success, cube 2's target height above
    its start; per cube, :func:`approach`.
    Tells a cube placed loosely (closest ~ final, small drift) from one placed within 0.5 cm and knocked
    off later (closest < 0.5 cm, drift > 0). A diagnostic, never a score."""
    import pandas as pd

    from envs import make_env
    from protocols.evaluation import Evaluator

    kept: dict[int, list[np.ndarray]] = {}
    evaluator = Evaluator("T", factory=lambda task: _trajectories(make_env(task), kept))
    try:
        records = evaluator.episodes(policy, n, seed)
    finally:
        evaluator.close()
    rows = []
    for i, e in enumerate(records):
        path = np.stack(kept[e.seed])  # (steps + 1, 6): both cubes' positions, the reset's first
        goal = np.asarray(e.first_obs["desired_goal"])
        row: dict[str, Any] = {"episode": i, "success": float(e.success), "goal2_height": float(goal[5] - path[0, 5])}
        for k in (0, 1):
            cube = approach(path[:, 3 * k : 3 * k + 3], goal[3 * k : 3 * k + 3])
            row |= {f"cube{k + 1}_{key}": value for key, value in cube.items()}
        rows.append(row)
    return pd.DataFrame(rows)


HANDOVER_LIFTS = (2, 4, 8)
"""Lengths (steps) of the scripted lift that ``tatd probe handover`` hands back to the policy after."""
HANDOVER_WAIT = 10
"""Steps after cube 1 first comes within :data:`PLACE_NEAR` of its target at which the probe looks and lifts
(at step 25 in an episode where it never does)."""
LIFT = np.array([0.0, 0.0, 1.0, 1.0], dtype=np.float32)
"""The scripted lift: the gripper straight up at full speed, fingers open."""
STAY = np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)
"""Staying: no motion, fingers open."""


def _min_q(policy: Any) -> Any:
    """``q(obs, action)``: the smallest of a TD3/DDPG policy's critics on one observation and action."""
    import torch as th

    sb3: Any = getattr(policy, "policy", None)
    if getattr(sb3, "critic", None) is None or not hasattr(sb3, "actor"):
        raise ValueError("the policy has no critic of actions (a DDPG-family policy is needed)")

    def q(obs: dict[str, np.ndarray], action: np.ndarray) -> float:
        batch, _ = sb3.obs_to_tensor({k: np.asarray(obs[k]) for k in ("observation", "achieved_goal", "desired_goal")})
        with th.no_grad():
            return min(float(v) for v in sb3.critic(batch, th.as_tensor(action, dtype=th.float32)[None]))

    return q


def handover(policy: Any, n: int = 50, seed: int = EVAL_SEED, lifts: tuple[int, ...] = HANDOVER_LIFTS) -> Any:
    """What a two-cube policy does between its cubes on T: its evaluation episodes (seeds ``seed + i``, success
    at the evaluation's 0.5 cm), one row per episode: success; whether cube 2 ever moved more than
    :data:`PLACE_NEAR` from its start; the step cube 1 first came within :data:`PLACE_NEAR` of its target
    (-1: never); and, in an episode where cube 2 never moved, at the step ``t0`` :data:`HANDOVER_WAIT` after that
    one: the critics' smallest Q of the policy's action, of :data:`STAY` and of :data:`LIFT`, and for each ``k`` in
    ``lifts`` the success when the lift acts for ``k`` steps from ``t0`` and the policy then acts to the end
    (NaN where cube 2 moved). Tells a policy stuck at a fixed point it can leave (a short lift, then success)
    from one that cannot do the second cube. A diagnostic, never a score: it acts on one episode at a time, and
    a forward pass on a batch of one rounds differently from the routine's batch of ten (``Evaluator``), so
    some episodes end otherwise than in the runner's evaluation."""
    import pandas as pd

    from envs import episode_steps
    from protocols.evaluation import episode_success, make_env

    q = _min_q(policy)
    steps = episode_steps("T")
    env = make_env("T")

    def run(episode_seed: int, lift_at: int = -1, lift: int = 0) -> tuple[float, list[dict[str, np.ndarray]]]:
        obs, _ = env.reset(seed=episode_seed)
        seen, info = [obs], dict[str, Any]()
        for t in range(steps):
            action = LIFT if lift_at <= t < lift_at + lift else np.asarray(policy.act(obs, deterministic=True))
            obs, _, _, _, info = env.step(action)
            seen.append(obs)
        return float(episode_success(info)), seen  # at the nominal 0.5 cm, as the runner scores

    rows = []
    try:
        for i in range(n):
            success, seen = run(seed + i)
            path = np.stack([o["achieved_goal"] for o in seen])
            goal = seen[0]["desired_goal"]
            moved = bool(np.linalg.norm(path[:, 3:] - path[0, 3:], axis=1).max() > PLACE_NEAR)
            near = np.flatnonzero(np.linalg.norm(path[:, :3] - goal[:3], axis=1) < PLACE_NEAR)
            row: dict[str, Any] = {"episode": i, "success": success, "moved_cube2": float(moved)}
            row["cube1_near_step"] = float(near[0]) if near.size else -1.0
            row |= {"q_policy": np.nan, "q_stay": np.nan, "q_lift": np.nan}
            row |= {f"success_lift{k}": np.nan for k in lifts}
            if not moved:
                t0 = min(int(near[0]) + HANDOVER_WAIT if near.size else 25, steps - 1)
                at = seen[t0]
                row |= {
                    "q_policy": q(at, np.asarray(policy.act(at, deterministic=True))),
                    "q_stay": q(at, STAY),
                    "q_lift": q(at, LIFT),
                }
                row |= {f"success_lift{k}": run(seed + i, t0, k)[0] for k in lifts}
            rows.append(row)
    finally:
        env.close()
    return pd.DataFrame(rows)


REWARD_DELTAS = (0.05, 0.01, 0.005)
"""Thresholds ``tatd probe rewards`` recomputes the sampled rewards at (m)."""


def _arm(protocol: Path, arm: str) -> tuple[Any, Any]:
    """The method of ``arm`` (a method of ``protocol``, with its settings but without its warm start) and
    its first seed's trial.

    :raises FileNotFoundError: when ``protocol`` does not exist.
    :raises ValueError: when the protocol is bad or has no method ``arm``.
    """
    import methods
    from protocols.spec import load_protocol
    from protocols.trials import expand

    spec = load_protocol(protocol)
    trials = [t for t in expand(spec, seeds=[spec.seeds[0]]) if t.method == arm]
    if not trials:
        raise ValueError(f"{protocol} has no method {arm!r}")
    trial = trials[0]
    overrides = {k: v for k, v in trial.overrides.items() if k != "init_from"}
    return methods.make_method(trial.registry_name, overrides), trial


def _arm_builder(protocol: Path, arm: str) -> Any:
    """A function building a fresh model of ``arm`` (:func:`_arm`), for probes of saved states that arm's
    runs wrote (raises as :func:`_arm`)."""
    from methods.base import Budget

    method, trial = _arm(protocol, arm)
    budget = Budget(trial.total_steps, trial.eval_interval, dict(trial.stage_steps))
    return lambda: method.build(trial.task, budget, trial.seed, None)[0]


def state_policy(protocol: Path, arm: str, source: Path) -> tuple[Any, int]:
    """The policy saved in the training state ``source`` (a stage snapshot or a run's ``state/``) of a run of
    ``arm`` of ``protocol``, with the normaliser it was trained with, and the state's step: a stage's policy
    to probe.

    :raises FileNotFoundError: when ``protocol`` or the state does not exist.
    :raises ValueError: when the protocol is bad, has no ``arm``, or the state does not fit its networks.
    """
    from methods import state
    from methods.policy import SB3Policy

    model = _arm_builder(protocol, arm)()
    step = state.load_policy(model, source)
    return SB3Policy(model.policy), step


def source_policy(folder: Path, args: argparse.Namespace) -> tuple[Any, int | None, int]:
    """The policy a probe command runs from ``folder``, the step of its state (``None`` for a trial's policy) and
    the first episode seed: a trial folder's policy file and the seed its trial was scored with, or a saved state's
    policy (with ``args.protocol`` and ``args.arm``; such a probe writes only to ``args.out``) and its arm's eval
    seed; ``args.seed`` wins where given.

    :raises FileNotFoundError: when the folder, its policy, the protocol or the state does not exist.
    :raises ValueError: when a state comes without ``--protocol``, ``--arm`` and ``--out``, or they do not fit it.
    """
    from methods.policy import SB3Policy

    if _is_trial(folder):
        return SB3Policy.load(_policy_file(folder)), None, _episode_seed(folder, args.seed)
    if args.protocol is None or args.arm is None or args.out is None:
        raise ValueError(f"{folder} is no trial folder; a saved state needs --protocol, --arm and --out")
    policy, step = state_policy(args.protocol, args.arm, folder)
    return policy, step, _arm(args.protocol, args.arm)[1].eval_seed if args.seed is None else args.seed


def rewarded(
    protocol: Path,
    arm: str,
    sources: list[Path],
    deltas: tuple[float, ...] = REWARD_DELTAS,
    batches: int = 20,
    batch_size: int = 2048,
    seed: int = 0,
    task: str | None = None,
) -> Any:
    """What the training sampler of ``arm`` (a method of ``protocol``, built as its first seed's trial)
    rewards on the replay buffer of each saved state in ``sources``: ``batches`` batches drawn as training
    draws them (relabelling, swaps) on ``task`` (default: the protocol's), the rewards recomputed at each of
    ``deltas``. The task is set, not left at the fresh model's first stage: a curriculum arm starts on A1,
    whose sampler relabels and rewards cube 1 alone. One row per (state, delta):
    the share of samples whose goal puts a cube in the air (``envs.two_cube.in_air``), the share of
    those rewarded, of the table-only ones rewarded, and the air goals' share of all rewarded samples. A
    diagnostic of the sampler, never a score."""
    import pandas as pd
    import torch as th

    from envs.two_cube import check_task, in_air
    from methods import state
    from protocols.spec import load_protocol

    build = _arm_builder(protocol, arm)
    task = check_task(task or load_protocol(protocol).task)
    rows = []
    for source in sources:
        model = build()
        state.warm_start(model, source)
        envs_ = [e.unwrapped for e in model.env.envs]
        table = float(envs_[0].height_offset)
        for env in envs_:
            env.set_task(task)
        for delta in deltas:
            for env in envs_:
                env.set_difficulty(delta)
            np.random.seed(seed)
            th.manual_seed(seed)
            air_n = table_n = air_r = table_r = 0
            for _ in range(batches):
                batch = model.replay_buffer.sample(batch_size)
                goal = batch.observations["desired_goal"].numpy()
                met = batch.rewards.numpy().ravel() == 0
                air = in_air(goal, table).any(axis=1)
                air_n, table_n = air_n + int(air.sum()), table_n + int((~air).sum())
                air_r, table_r = air_r + int((met & air).sum()), table_r + int((met & ~air).sum())
            rows.append(
                {
                    "state": str(source),
                    "task": task,
                    "delta": delta,
                    "samples": air_n + table_n,
                    "air_goal_share": air_n / max(air_n + table_n, 1),
                    "air_goals_rewarded": air_r / max(air_n, 1),
                    "table_goals_rewarded": table_r / max(table_n, 1),
                    "air_share_of_rewarded": air_r / max(air_r + table_r, 1),
                }
            )
    return pd.DataFrame(rows)


CARRY_CONDITION = "T, cube 1 placed, cube 2 held"
"""The :data:`PROBES` condition the carry probe starts from: all that is left of T is to carry cube 2 up."""
CARRY_GAIN = 10.0
"""The scripted carry's step towards cube 2's target: gain on the grip point's offset, clipped to [-1, 1]."""
CARRY_LOOKS = 10
"""Every this many steps of the scripted carry, the critic compares its action with the policy's."""


def carry_action(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The scripted carry: fingers closed, the grip point driven to cube 2's target (one observation)."""
    from envs.two_cube import OBS_GRIP_POS

    move = np.clip(CARRY_GAIN * (obs["desired_goal"][3:6] - obs["observation"][OBS_GRIP_POS]), -1.0, 1.0)
    return np.concatenate([move, [-1.0]]).astype(np.float32)


def _rollout(env: Any, seed: int, act: Any, look: Any, reward: Any, gamma: float, steps: int) -> tuple[float, ...]:
    """One episode of ``act`` from ``env.reset(seed=seed)``: its discounted return under ``reward`` on T at
    :data:`NEAR`, whether T is met there at the end, and the mean of ``look(t, obs, action)`` where not None."""
    obs, _ = env.reset(seed=seed)
    ret, discount, looks = 0.0, 1.0, []
    for t in range(steps):
        action = act(obs)
        if (seen := look(t, obs, action)) is not None:
            looks.append(seen)
        obs, *_ = env.step(action)
        ret += discount * float(reward(obs["achieved_goal"], obs["desired_goal"], "T", NEAR))
        discount *= gamma
    met = float(reward(obs["achieved_goal"], obs["desired_goal"], "T", NEAR) == 0.0)
    return ret, met, float(np.mean(looks))


def carry(protocol: Path, arm: str, sources: list[Path], n: int = 12, seed: int = EVAL_SEED) -> Any:
    """How the critic of each saved state (of a run of ``arm`` of ``protocol``) values carrying a held cube
    to the air, against what carrying earns. From the episodes of :data:`CARRY_CONDITION` (seeds ``seed + i``),
    the state's greedy policy and :func:`carry_action` each act for the episode; one row per state: the first
    critic's Q of each one's first action, the discounted return each earns under the arm's training reward on
    T at :data:`NEAR` (T's first delta), the share of episodes each ends with T met there, the policy's mean
    gripper command over its first :data:`CARRY_LOOKS` steps (-1: closed), and along the carry's path the mean
    of Q(carry's action) - Q(policy's action). A critic that has learnt the carry rates it above the policy's
    drop; one that has not rates them alike. A diagnostic of values, never a score."""
    import pandas as pd
    import torch as th

    from envs import REWARDS, episode_steps
    from methods import state

    build = _arm_builder(protocol, arm)
    reward = REWARDS[_arm(protocol, arm)[0].config.reward]
    task, start = next((t, st) for name, t, st in PROBES if name == CARRY_CONDITION)
    rows = []
    for source in sources:
        model = build()
        step = state.load_policy(model, source)
        policy = model.policy

        def q(obs: dict[str, np.ndarray], action: np.ndarray, policy: Any = policy) -> float:
            batch = {k: th.as_tensor(np.asarray(v)[None], dtype=th.float32) for k, v in obs.items()}
            with th.no_grad():
                return float(policy.critic(batch, th.as_tensor(action[None]))[0])

        def greedy(obs: dict[str, np.ndarray], policy: Any = policy) -> np.ndarray:
            return np.clip(policy.predict(obs, deterministic=True)[0], -1.0, 1.0).astype(np.float32)

        def grip(t: int, obs: Any, action: np.ndarray) -> float | None:
            return float(action[3]) if t < CARRY_LOOKS else None

        def advantage(t: int, obs: Any, action: np.ndarray) -> float | None:
            return q(obs, action) - q(obs, greedy(obs)) if t % CARRY_LOOKS == 0 else None

        env = _probe_env(task, start)
        found: dict[str, list[float]] = {}
        try:
            for i in range(n):
                first = env.reset(seed=seed + i)[0]
                found.setdefault("q_policy", []).append(q(first, greedy(first)))
                found.setdefault("q_carry", []).append(q(first, carry_action(first)))
                run = (env, seed + i)
                for actor, act, look, name in (
                    ("policy", greedy, grip, "policy_grip"),
                    ("carry", carry_action, advantage, "carry_advantage"),
                ):
                    ret, met, seen = _rollout(*run, act, look, reward, float(model.gamma), episode_steps(task))
                    for key, value in ((f"return_{actor}", ret), (f"success_{actor}", met), (name, seen)):
                        found.setdefault(key, []).append(value)
        finally:
            env.close()
        rows.append({"state": str(source), "step": step, **{k: float(np.mean(v)) for k, v in found.items()}})
    return pd.DataFrame(rows)


def _arm_states(p: argparse.ArgumentParser, arm_help: str, rows: str) -> None:
    """The arguments of a probe of saved states of a protocol's arm: PROTOCOL ARM STATE... --out CSV."""
    p.add_argument("protocol", type=Path)
    p.add_argument("arm", help=arm_help)
    p.add_argument(
        "states",
        type=Path,
        nargs="+",
        help="saved training states (state/, the folder holding one, or a stage snapshot)",
    )
    p.add_argument("--out", type=Path, required=True, help=f"the CSV to write ({rows})")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``tatd probe {film,episodes,cubes,goals,hold,rewards,carry,place}``."""
    probe = sub.add_parser("probe", help="run a stored policy and store what it did beside it (the report reads it)")
    kinds = probe.add_subparsers(dest="probe", required=True)
    p = kinds.add_parser("film", help=f"frames of the best finished {FILMED} trial of a store, for its report")
    p.add_argument("store", type=Path)
    p.add_argument("--method", default=FILMED)
    p.set_defaults(func=_inputs_checked(cmd_film))
    p = kinds.add_parser("episodes", help="a Fetch policy's evaluation episodes, one row each (episodes.csv)")
    p.add_argument("env")
    p.add_argument(
        "folder",
        type=Path,
        help="a trial folder (or an old tatd train run folder), or a saved state (with --protocol, --arm)",
    )
    p.add_argument("--seed", type=natural, default=None, help="first episode seed (default: the trial's eval.seed)")
    p.add_argument("--protocol", type=Path, default=None, help="the protocol whose run saved the state")
    p.add_argument("--arm", default=None, help="the protocol's method whose run saved the state")
    p.add_argument(
        "--out", type=Path, default=None, help="the CSV to write (default: episodes.csv in the trial folder)"
    )
    p.set_defaults(func=_inputs_checked(cmd_episodes))
    p = kinds.add_parser(
        "cubes", help="two-cube policies on A1, A2 and T goals, placed starts and a held cube 2 (probe.csv)"
    )
    p.add_argument("folders", type=Path, nargs="+", help="trial folders, or saved states (with --protocol, --arm)")
    p.add_argument("--seed", type=natural, default=None, help="first episode seed (default: the trial's eval.seed)")
    p.add_argument("--protocol", type=Path, default=None, help="the protocol whose runs saved the states")
    p.add_argument("--arm", default=None, help="the protocol's method whose runs saved the states")
    p.add_argument("--out", type=Path, default=None, help="one CSV for all sources (default: probe.csv in each)")
    p.add_argument("--episodes", type=count, default=50, help="episodes per condition")
    p.set_defaults(func=_inputs_checked(cmd_cubes))
    p = kinds.add_parser("goals", help="how T's air targets normalise under saved states' goal statistics")
    p.add_argument("states", type=Path, nargs="+", help="saved training states (state/ or the folder holding one)")
    p.add_argument("--out", type=Path, required=True, help="the CSV to write (one row per state)")
    p.add_argument("--episodes", type=count, default=50)
    p.add_argument(
        "--seed", type=natural, default=EVAL_SEED, help="first reset seed (default: the protocols' eval.seed)"
    )
    p.set_defaults(func=_inputs_checked(cmd_goals))
    p = kinds.add_parser("hold", help="how long a cube held in the air survives the core's exploration noise")
    p.add_argument("--out", type=Path, required=True, help="the CSV to write (one row per exploration setting)")
    p.add_argument("--episodes", type=count, default=20)
    p.add_argument("--steps", type=count, default=50, help="steps the hold is timed over")
    p.set_defaults(func=_inputs_checked(cmd_hold))
    p = kinds.add_parser("rewards", help="which replayed samples an arm's training sampler rewards, at several deltas")
    _arm_states(p, "the protocol's method whose sampler draws (its first seed's trial)", "one row per state and delta")
    p.add_argument("--batches", type=count, default=20)
    p.add_argument("--task", default=None, help="the task the sampler draws for (default: the protocol's)")
    p.set_defaults(func=_inputs_checked(cmd_rewards))
    p = kinds.add_parser("carry", help="how saved states' critics value carrying a held cube to the air")
    _arm_states(p, "the protocol's method whose runs saved the states", "one row per state")
    p.add_argument("--episodes", type=count, default=12)
    p.set_defaults(func=_inputs_checked(cmd_carry))
    p = kinds.add_parser("place", help="how a two-cube policy's T evaluation episodes bring each cube to its target")
    p.add_argument("folder", type=Path, help="a finished trial folder (its policy)")
    p.add_argument("--out", type=Path, required=True, help="the CSV to write (one row per episode)")
    p.add_argument("--episodes", type=count, default=50)
    p.add_argument("--seed", type=natural, default=None, help="first episode seed (default: the trial's eval.seed)")
    p.set_defaults(func=_inputs_checked(cmd_place))
    p = kinds.add_parser(
        "handover", help="whether a two-cube policy's T episodes that never move cube 2 are stuck at a fixed point"
    )
    p.add_argument("folder", type=Path, help="a finished trial folder (its policy)")
    p.add_argument("--out", type=Path, required=True, help="the CSV to write (one row per episode)")
    p.add_argument("--episodes", type=count, default=50)
    p.add_argument("--seed", type=natural, default=None, help="first episode seed (default: the trial's eval.seed)")
    p.set_defaults(func=_inputs_checked(cmd_handover))


FOLDER_ARGUMENTS = ("store", "folder", "folders", "states")
"""The probes' arguments that name existing folders (a store, trial folders, saved states)."""


def _inputs_checked(cmd: Any) -> Any:
    """``cmd`` run once its paths are checked: every folder argument an existing folder, ``--out`` a file it can
    write. Bad input then stops before a probe runs (which can take minutes), with nothing written."""

    @functools.wraps(cmd)
    def checked(args: argparse.Namespace) -> int:
        for name in FOLDER_ARGUMENTS:
            value = getattr(args, name, None)
            for path in value if isinstance(value, list) else [] if value is None else [value]:
                if not path.is_dir():
                    raise ValueError(f"{path}: {'not a folder' if path.exists() else 'no such folder'}")
        if getattr(args, "out", None) is not None:
            store.check_out_file(args.out)
        return int(cmd(args))

    return checked


def _store_table(table: Any, out: Path, shown: Any) -> int:
    """Write a probe's ``table`` to the CSV ``out``, print ``shown`` (the table as read) and where it went."""
    store.atomic_write_text(out, table.to_csv(index=False))
    print(shown.to_string(index=False))
    print(f"stored in {out}")
    return 0


def cmd_film(args: argparse.Namespace) -> int:
    line = film_store(args.store, args.method)  # bad input raises: one line, exit code 2 (protocols.cli)
    done = line.startswith("filmstrip")
    print(line, file=sys.stdout if done else sys.stderr)
    return 0 if done else 1  # 1: the renderer failed on good input


def cmd_episodes(args: argparse.Namespace) -> int:
    folder = args.folder
    try:  # the policy loaded first: a bad folder, protocol or arm runs nothing and writes nothing
        policy, step, seed = source_policy(folder, args)
        _fits(policy, args.env, folder)
    except (FileNotFoundError, ValueError) as error:
        print(f"tatd probe episodes: {error}", file=sys.stderr)
        return 2
    table = episodes(args.env, policy, seed=seed)
    out = args.out or folder / EPISODES_FILE
    store.atomic_write_text(out, table.to_csv(index=False))
    print(table.round(3).to_string(index=False))
    failed = sorted(table.goal_height[~table.success].round(3))
    at = "" if step is None else f" at step {step}"
    print(f"success {table.success.mean():.2f}{at}; goal heights of the failed episodes (m): {failed}")
    print(f"stored in {out}")
    return 0


def _fits(policy: Any, env_id: str, source: Path) -> None:
    """Raise ``ValueError`` (one line) when ``policy`` (from ``source``) was trained on observations of other
    shapes than ``env_id``'s (a two-cube task name or a gymnasium id)."""
    from protocols.evaluation import make_env

    space = getattr(getattr(policy, "policy", None), "observation_space", None)
    if space is None:
        return
    env = make_env(env_id)
    try:
        want = {k: v.shape for k, v in env.observation_space.items()}  # type: ignore[attr-defined]
    finally:
        env.close()
    have = {k: v.shape for k, v in space.items()}
    if have != want:
        raise ValueError(f"{source}: its policy was trained for other observations ({have}) than {env_id}'s ({want})")


def _is_trial(folder: Path) -> bool:
    """Whether ``folder`` is a trial (or old run) folder holding a policy, not a saved training state."""
    return (folder / store.TRIAL_FILE).exists() or (folder / "policy.pt").exists()


def cmd_cubes(args: argparse.Namespace) -> int:
    import pandas as pd

    try:  # every policy loaded and fitted first: a bad source, protocol or arm runs nothing and writes nothing
        policies = [(f, *source_policy(f, args)) for f in args.folders]
        for folder, policy, _, _ in policies:
            _fits(policy, "T", folder)
    except (FileNotFoundError, ValueError) as error:
        print(f"tatd probe cubes: {error}", file=sys.stderr)
        return 2
    tables = []
    for folder, policy, step, seed in policies:
        table = cubes(policy, n=args.episodes, seed=seed)
        print(f"{folder}:\n{table.round(3).to_string(index=False)}")
        if args.out is None:
            store.atomic_write_text(folder / CUBES_FILE, table.to_csv(index=False))
            print(f"stored in {folder / CUBES_FILE}")
        tables.append(table.assign(source=str(folder), step=step, seed=seed))
    if args.out is not None:
        store.atomic_write_text(args.out, pd.concat(tables).to_csv(index=False))
        print(f"stored in {args.out}")
    return 0


def cmd_goals(args: argparse.Namespace) -> int:
    try:
        table = goal_inputs(args.states, args.episodes, args.seed)
    except FileNotFoundError as error:
        print(f"tatd probe goals: {error}", file=sys.stderr)
        return 2
    return _store_table(table, args.out, table.drop(columns="state").round(3))


def cmd_hold(args: argparse.Namespace) -> int:
    table = hold(episodes=args.episodes, steps=args.steps)
    return _store_table(table, args.out, table)


def cmd_rewards(args: argparse.Namespace) -> int:
    try:
        table = rewarded(args.protocol, args.arm, args.states, batches=args.batches, task=args.task)
    except (FileNotFoundError, ValueError) as error:  # a ProtocolError is a ValueError
        print(f"tatd probe rewards: {error}", file=sys.stderr)
        return 2
    return _store_table(table, args.out, table.drop(columns="state").round(3))


def cmd_carry(args: argparse.Namespace) -> int:
    try:
        table = carry(args.protocol, args.arm, args.states, n=args.episodes)
    except (FileNotFoundError, ValueError) as error:  # a ProtocolError is a ValueError
        print(f"tatd probe carry: {error}", file=sys.stderr)
        return 2
    return _store_table(table, args.out, table.drop(columns="state").round(3))


def _trial_policy(args: argparse.Namespace, kind: str, check: Any = None) -> Any:
    """The policy of the trial folder a ``tatd probe KIND FOLDER`` command names, passed to ``check`` (which
    raises ``ValueError`` for a policy the probe cannot read); None after one line on stderr for bad input (no
    policy, a policy ``check`` refuses)."""
    from methods.policy import SB3Policy

    try:
        policy = SB3Policy.load(_policy_file(args.folder))
        _fits(policy, "T", args.folder)
        if check is not None:
            check(policy)
    except (FileNotFoundError, ValueError) as error:
        print(f"tatd probe {kind}: {error}", file=sys.stderr)
        return None
    return policy


def cmd_place(args: argparse.Namespace) -> int:
    if (policy := _trial_policy(args, "place")) is None:
        return 2
    table = placement(policy, args.episodes, _episode_seed(args.folder, args.seed))
    shown = table.drop(columns="episode").describe().loc[["mean", "25%", "50%", "75%"]].round(4)
    return _store_table(table, args.out, shown.reset_index())


def cmd_handover(args: argparse.Namespace) -> int:
    if (policy := _trial_policy(args, "handover", _min_q)) is None:
        return 2
    table = handover(policy, args.episodes, _episode_seed(args.folder, args.seed))
    stuck = table[table["moved_cube2"] == 0.0]
    shown = stuck.drop(columns=["episode", "moved_cube2"]).describe().loc[["count", "mean", "min", "max"]]
    print(f"{len(stuck)} of {len(table)} episodes never moved cube 2; success {table['success'].mean():.3f}")
    return _store_table(table, args.out, shown.round(3).reset_index())


if __name__ == "__main__":
    sys.exit(_render_child(sys.argv[1:]))
