"""The two-cube Fetch task family of TATD-HER: ``T``, ``A1`` and ``A2`` with a success threshold ``delta``.

Cube 1 (red) always goes to a target on the table. Cube 2 (green) goes to a second table target (``A2``), to a
target in the air (``T``) or is ignored by the reward (``A1``, where its target is simply its start position).
The reward is the paper's sparse eq. (5) for ``A1`` and eq. (6) for ``A2`` and ``T``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import gymnasium_robotics
import mujoco
import numpy as np
from gymnasium.utils import EzPickle
from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv
from gymnasium_robotics.utils.mujoco_utils import MujocoModelNames
from gymnasium_robotics.utils.rotations import mat2euler

TASKS = ("A1", "A2", "T")
NOMINAL_DELTA = 0.005

OBS_GRIP_POS = slice(0, 3)
OBS_CUBE1_POS = slice(3, 6)
OBS_CUBE2_POS = slice(6, 9)
OBS_CUBE1_REL_POS = slice(9, 12)
OBS_CUBE2_REL_POS = slice(12, 15)
OBS_GRIPPER_STATE = slice(15, 17)
OBS_DIM = 40


def _cube_swap_obs() -> np.ndarray:
    index = np.arange(OBS_DIM)
    # cube positions, positions relative to the gripper, rotations, linear and angular velocities: 3 each
    for first in (3, 9, 17, 23, 29):
        index[first : first + 3], index[first + 3 : first + 6] = (
            index[first + 3 : first + 6],
            index[first : first + 3].copy(),
        )
    return index


CUBE_SWAP_OBS = _cube_swap_obs()
"""Permutation of the observation's entries that exchanges cube 1 and cube 2 (``obs[CUBE_SWAP_OBS]``)."""
CUBE_SWAP_GOAL = np.array([3, 4, 5, 0, 1, 2])
"""Permutation of a goal (achieved or desired) that exchanges the two cubes' slices."""
SYMMETRIC_TASKS = ("A2", "T")
"""Tasks whose reward (eq. 6) is unchanged when both cubes and both targets exchange slots."""

MODEL_XML = Path(__file__).parent / "assets" / "two_cube.xml"
FETCH_ASSETS = Path(gymnasium_robotics.__file__).parent / "envs" / "assets" / "fetch"

OBJ_RANGE = 0.15
"""Cubes and table targets are drawn uniformly within this many metres (x and y) of the gripper's start."""
AIR_HEIGHT = (0.05, 0.30)
"""Range of an air target's height above the resting cube centre (m), as reachable as FetchPickAndPlace's."""
MIN_SEPARATION = 0.08
"""Least distance (m) between any two of the cubes and targets at reset: no overlap, and no cube starts
within 5 cm of its target."""


class Layout:
    """How a reset draws cubes and targets: the points (cube 1, cube 2, target 1 and, but on ``A1``, target 2)
    are drawn uniformly and redrawn until every pair that :meth:`apart` names is :data:`MIN_SEPARATION`
    apart. ``TwoCubeEnv(layout=...)`` takes a name of :data:`LAYOUTS` or an instance (a layout of one's own)."""

    name = "separated"

    def apart(self, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (rows, columns) of the drawn points kept apart: here every pair, so no cube starts
        near its target (the default: its random draws are the suite's since the start)."""
        return np.triu_indices(n_points, 1)


class FetchLayout(Layout):
    """As gymnasium-robotics' Fetch tasks draw them: targets independent of the cubes; only cube 1 - cube 2
    and target 1 - target 2 are kept apart (no overlap), so a cube can start on or near its own target (free
    starts at a coarse delta) or on the other cube's. A lever (not the paper's), for training resets."""

    name = "fetch"
    _PAIRS: ClassVar[dict[int, tuple[np.ndarray, np.ndarray]]] = {
        3: (np.array([0]), np.array([1])),  # A1 draws cube 1, cube 2, target 1: only the cubes kept apart
        4: (np.array([0, 2]), np.array([1, 3])),
    }

    def apart(self, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        return self._PAIRS[n_points]


class FetchTwoTargetLayout(FetchLayout):
    """Fetch's draws (:class:`FetchLayout`) on the tasks with two targets to reach (A2, T); A1 draws as the
    default does. The A2 screen's free starts without changing the A1 stage a curriculum begins with (the
    Fetch layout on A1 was behind the separated one in ``recipe``'s A1 runs). A lever, for training resets."""

    name = "fetch_a2"

    def apart(self, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        return Layout.apart(self, n_points) if n_points == 3 else super().apart(n_points)


LAYOUTS = {layout.name: layout for layout in (Layout(), FetchLayout(), FetchTwoTargetLayout())}
"""The shipped layouts by name: ``"separated"`` (the default), ``"fetch"`` and ``"fetch_a2"``."""

GRASP_SUBSTEPS = 100
"""Simulator substeps a grasped start closes the fingers over (5 control steps; 2.4 cm per finger by then)."""
OPEN_FINGER = 0.05
"""Finger joint opening (m) a grasped start closes from."""
PLACED_START_TASKS = ("A2", "T")
"""Tasks where a placed start (``envs.levers.PlacedStart``) applies: those with a second cube to place."""
GRASPED_START_TASKS = ("T",)
"""Tasks where a grasped start (``envs.levers.GraspedStart``) applies: those with a target in the air."""
AIR_TARGET_TASKS = ("A2",)
"""Tasks where an air target (``envs.levers.AirTarget``) applies: those with cube 2's target on the table."""
HANDOVER_TASKS = ("T",)
"""Tasks where a handover start (``envs.levers.HandoverStart``) applies: cube 1 placed, cube 2 bound for the air."""
HOVER_HEIGHT = (0.01, 0.04)
"""Heights (m) of the grip point above cube 1's centre that a handover start draws from (uniform): where the
recipe's final T policies came to rest after placing cube 1, about 2 cm above it (results/README.md, "T's
handover")."""
HANDOVER_CLEARANCE = 0.11
"""A handover start keeps the plain reset where cube 2 stands within this (m, on the table) of cube 1's target:
the open fingers reach ~7.3 cm from the grip point, cube 2's half-width adds 2.5 cm, so nearer than that a finger
would start inside cube 2 (measured: 4 of 200 Fetch-layout T resets at 8-11 cm)."""
HOVER_SUBSTEPS = 200
"""Simulator substeps a handover start moves the gripper over (10 control steps, as Fetch's own setup moves it;
measured: the grip point within 0.3 mm of its target and the arm's joint speeds below 0.1 by then)."""

MOVED = 0.01
"""A cube counts as moved (``info["moved_cube*"]``, metres from its start) beyond this: 1 cm."""
HELD = 0.03
"""A cube counts as held within this distance of the grip point with the fingers closed on it (m)."""
HELD_WIDTH = (0.02, 0.06)
"""Finger opening (m, both fingers) of a grip closed on a cube: ~5 cm on the 5 cm cube, ~10 cm open, ~0 shut."""
AIR = 0.02
"""A target this far above the table (its cube's height at rest) is in the air (m)."""


def held_cubes(observation: np.ndarray) -> np.ndarray:
    """Which cube each observation's gripper holds, ``(n, 2)`` bool over ``(n, OBS_DIM)``: the cube within
    :data:`HELD` of the grip point with the fingers :data:`HELD_WIDTH` apart."""
    obs = np.asarray(observation)
    width = obs[:, OBS_GRIPPER_STATE].sum(axis=1)
    closed = (width > HELD_WIDTH[0]) & (width < HELD_WIDTH[1])
    near = [np.linalg.norm(obs[:, rel], axis=1) < HELD for rel in (OBS_CUBE1_REL_POS, OBS_CUBE2_REL_POS)]
    return np.stack(near, axis=1) & closed[:, None]


def in_air(goal: np.ndarray, table: float) -> np.ndarray:
    """Which cube's target each goal ``(n, 6)`` puts in the air, ``(n, 2)`` bool: more than :data:`AIR` above
    ``table`` (the env's ``height_offset``)."""
    return np.asarray(goal)[:, 2::3] > table + AIR


def air_goals(obs: Mapping[str, np.ndarray], table: float) -> np.ndarray:
    """Whether each observation of a batch has a target in the air (:func:`in_air`): the episodes where
    :func:`held_for_air` can hold."""
    return np.asarray(in_air(obs["desired_goal"], table).any(axis=1))


def held_for_air(obs: Mapping[str, np.ndarray], table: float) -> np.ndarray:
    """Whether each observation of a batch (a dict of ``(n, ...)`` arrays) has the gripper holding a cube
    (:func:`held_cubes`) whose target is in the air (:func:`in_air`): the states where opening the fingers
    drops a cube that has to stay up."""
    return np.asarray((held_cubes(obs["observation"]) & in_air(obs["desired_goal"], table)).any(axis=1))


RELAY_PLACED = 0.02
"""Cube 1 counts as placed for a relay (:func:`relay_goals`) within this of its target, and cube 2 as under its air
target within this of it on the table (m): the recipe's final T policies stall with cube 1 within 1 cm
(results/README.md, "T's handover")."""


def relay_goals(obs: Mapping[str, np.ndarray], table: float) -> tuple[np.ndarray, np.ndarray]:
    """The handover states of a batch of observations and the goals a relay acts for there (the core's
    ``relay_share``): the rows whose cube 2 target is in the air (:func:`in_air`), whose cube 1 lies within
    :data:`RELAY_PLACED` of its target and whose cube 2 still rests on the table, not held (:func:`held_cubes`),
    not lifted above :data:`AIR` and not yet under its target (farther than :data:`RELAY_PLACED` from it on the
    table); their goals with cube 2's target brought down to the table under it, the kind of goal A2 trained,
    and the other rows' goals unchanged. Returns ``(rows, goals)``."""
    o, g = np.asarray(obs["observation"]), np.asarray(obs["desired_goal"])
    cube2 = o[:, OBS_CUBE2_POS]
    placed = np.linalg.norm(o[:, OBS_CUBE1_POS] - g[:, :3], axis=1) < RELAY_PLACED
    resting = (cube2[:, 2] < table + AIR) & ~held_cubes(o)[:, 1]
    away = np.linalg.norm(cube2[:, :2] - g[:, 3:5], axis=1) > RELAY_PLACED  # under it, the relay's goal is met
    rows = in_air(g, table)[:, 1] & placed & resting & away
    goals = g.copy()
    goals[rows, 5] = table
    return rows, goals


_ROT_CTRL = np.array([1.0, 0.0, 1.0, 0.0])
_INITIAL_QPOS = {
    "robot0:slide0": 0.405,
    "robot0:slide1": 0.48,
    "robot0:slide2": 0.0,
    "object0:joint": [1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0],
    "object1:joint": [1.25, 0.97, 0.4, 1.0, 0.0, 0.0, 0.0],
}


def check_task(task: str) -> str:
    """Return ``task`` if it names a task of the family.

    :raises ValueError: for any other name.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}: expected one of {TASKS}")
    return task


def check_delta(delta: float) -> float:
    """Return ``delta`` as a float if it is a usable success threshold (finite, > 0, metres).

    :raises ValueError: otherwise.
    """
    value = float(delta)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"difficulty delta must be a finite threshold > 0 (metres), got {delta!r}")
    return value


def cube_distances(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """Distances of cube 1 and cube 2 to their targets, shape ``(..., 2)``, over any leading batch shape."""
    diff = np.asarray(achieved_goal, dtype=np.float64) - np.asarray(desired_goal, dtype=np.float64)
    return np.linalg.norm(diff.reshape(*diff.shape[:-1], 2, 3), axis=-1)


def task_distance(achieved_goal: np.ndarray, desired_goal: np.ndarray, task: str) -> np.ndarray:
    """The distance that decides success, over any leading batch shape: cube 1's for ``A1``, the larger of
    the two cubes' for ``A2`` and ``T`` (both must be within the threshold)."""
    return _required(cube_distances(achieved_goal, desired_goal), task)


def _required(dist: np.ndarray, task: str) -> np.ndarray:
    return dist[..., 0] if check_task(task) == "A1" else dist.max(axis=-1)


def success(achieved_goal: np.ndarray, desired_goal: np.ndarray, task: str, delta: float) -> np.ndarray:
    """Whether each cube the task requires is closer than ``delta`` to its target (bool over the batch shape).

    :param achieved_goal: cube positions, shape ``(..., 6)``.
    :param desired_goal: target positions, shape ``(..., 6)``.
    :param task: ``"A1"`` counts cube 1 only; ``"A2"`` and ``"T"`` count both cubes.
    :param delta: success threshold in metres.
    """
    return task_distance(achieved_goal, desired_goal, task) < check_delta(delta)


def sparse_reward(achieved_goal: np.ndarray, desired_goal: np.ndarray, task: str, delta: float) -> np.ndarray:
    """The paper's sparse reward, eq. (5) for ``A1`` and eq. (6) for ``A2``/``T``: 0 on success, else -1.

    Pure, so replay batches can be relabelled without an env. Returns float32 over the batch shape.
    """
    return success(achieved_goal, desired_goal, task, delta).astype(np.float32) - np.float32(1.0)


def per_cube_reward(achieved_goal: np.ndarray, desired_goal: np.ndarray, task: str, delta: float) -> np.ndarray:
    """A working variant of eq. (6), not the paper's: minus the share of the task's required cubes farther
    than ``delta`` from their targets (``A2``/``T``: -1, -0.5 or 0; ``A1``: eq. (5) exactly). Success is
    unchanged (0 only when every required cube is placed). Returns float32 over the batch shape."""
    dist = cube_distances(achieved_goal, desired_goal)
    if check_task(task) == "A1":
        dist = dist[..., :1]
    return -np.mean(dist >= check_delta(delta), axis=-1).astype(np.float32)


REWARDS = {"sparse": sparse_reward, "per_cube": per_cube_reward}
"""Training rewards of the replay sampler (``methods.her_family``'s ``reward`` setting; the env's own reward
is always the paper's): ``"sparse"`` is eq. (5)/(6); ``"per_cube"`` is a working variant (not the paper's)
that pays each required cube's share, so cube 1 alone placed earns -0.5 on ``A2`` and ``T``."""


DIAGNOSTIC_KEYS = ("dist_cube1", "dist_cube2", "moved_cube2")
"""The two-cube family's evaluation diagnostics (:func:`episode_diagnostics`)."""


def episode_diagnostics(last_infos: list[dict[str, Any]]) -> dict[str, float]:
    """The two-cube family's diagnostics of a set of episodes, from their last-step infos: the median
    last-step distance of each cube to its target, and the fraction of episodes that end with cube 2 moved
    (more than :data:`MOVED`, 1 cm), which tells a policy that ignores cube 2 from one that moves it to the
    wrong place. Never scores; the runner's evaluation asks the env class for them."""
    return {
        "dist_cube1": float(np.median([i["dist_cube1"] for i in last_infos])),
        "dist_cube2": float(np.median([i["dist_cube2"] for i in last_infos])),
        "moved_cube2": float(np.mean([i["moved_cube2"] > MOVED for i in last_infos])),
    }


class TwoCubeEnv(MujocoFetchEnv, EzPickle):
    """Fetch arm (mocap control, 20 substeps, 4-D action) with two 5 cm cubes and two targets.

    :param task: ``"T"``, ``"A1"`` or ``"A2"``; settable later with :meth:`set_task`.
    :param delta: success threshold in metres; settable later with :meth:`set_difficulty`.
    :param layout: a name of :data:`LAYOUTS` (``"separated"``, the default) or a :class:`Layout`.
    :param kwargs: passed to the Fetch base (``render_mode``, ``width``, ``height``...).
    """

    def __init__(
        self,
        task: str = "T",
        delta: float = NOMINAL_DELTA,
        layout: str | Layout = "separated",
        **kwargs: Any,
    ) -> None:
        if not isinstance(layout, Layout) and layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}: expected one of {tuple(LAYOUTS)} or a Layout")
        self.layout = layout if isinstance(layout, Layout) else LAYOUTS[layout]
        self.task = check_task(task)
        self.delta = check_delta(delta)
        self.air_cap = AIR_HEIGHT[1]  # T's air targets at most this high above the table (set_air_cap)
        MujocoFetchEnv.__init__(
            self,
            model_path=str(MODEL_XML),
            has_object=True,
            block_gripper=False,
            n_substeps=20,
            gripper_extra_height=0.2,
            target_in_the_air=task == "T",
            target_offset=0.0,
            obj_range=OBJ_RANGE,
            target_range=OBJ_RANGE,
            distance_threshold=self.delta,
            initial_qpos=_INITIAL_QPOS,
            reward_type="sparse",
            **kwargs,
        )
        EzPickle.__init__(
            self,
            task=task,
            delta=delta,
            layout=layout,
            **kwargs,
        )

    # Task and difficulty
    # ----------------------------

    episode_diagnostics = staticmethod(episode_diagnostics)
    """The family's evaluation diagnostics (module :func:`episode_diagnostics`), found on the env class."""

    def set_task(self, name: str) -> None:
        """Switch the task: the reward changes at once, the way targets are drawn from the next reset."""
        self.task = check_task(name)
        self.target_in_the_air = name == "T"

    def set_air_cap(self, cap: float) -> None:
        """Draw T's air targets at most ``cap`` metres above the table (within :data:`AIR_HEIGHT`) from the
        next reset: a training lever's schedule (``air_ramp``); at the default, T's own 5-30 cm."""
        if not AIR_HEIGHT[0] <= cap <= AIR_HEIGHT[1]:
            raise ValueError(f"air cap must lie within {AIR_HEIGHT} m above the table, got {cap!r}")
        self.air_cap = float(cap)

    def set_difficulty(self, delta: float) -> None:
        """Set the success threshold ``delta`` (metres) used by the reward and ``info["is_success"]``."""
        self.delta = check_delta(delta)
        self.distance_threshold = self.delta

    def goal_workspace(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of a goal (both cubes' slices) over the family's whole workspace, whatever the task:
        x and y uniform within :data:`OBJ_RANGE` of the gripper's start, z uniform from the table to the
        highest air target. Fixed goal statistics that do not drift when a curriculum changes the task."""
        low = np.array([*(self.initial_gripper_xpos[:2] - OBJ_RANGE), self.height_offset])
        high = np.array([*(self.initial_gripper_xpos[:2] + OBJ_RANGE), self.height_offset + AIR_HEIGHT[1]])
        mean, std = (low + high) / 2, (high - low) / np.sqrt(12.0)
        return np.tile(mean, 2), np.tile(std, 2)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """The env's reward under the current task and ``delta``, vectorised over any leading batch shape."""
        return sparse_reward(achieved_goal, desired_goal, self.task, self.delta)

    def _is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return success(achieved_goal, desired_goal, self.task, self.delta).astype(np.float32)

    # Simulation
    # ----------------------------

    def _initialize_simulation(self) -> None:
        xml = Path(self.fullpath).read_text().replace("{fetch_dir}", str(FETCH_ASSETS))
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._model_names = MujocoModelNames(self.model)
        self.model.vis.global_.offwidth = self.width
        self.model.vis.global_.offheight = self.height
        self._cache_ids()
        self._env_setup(initial_qpos=_INITIAL_QPOS)
        self.initial_time = self.data.time
        self.initial_qpos = np.copy(self.data.qpos)
        self.initial_qvel = np.copy(self.data.qvel)

    def _cache_ids(self) -> None:
        """Look up every id and address a step needs once, instead of by name on every step."""
        m, names = self.model, self._model_names
        self._grip_site = names.site_name2id["robot0:grip"]
        self._cube_sites = [names.site_name2id["object0"], names.site_name2id["object1"]]
        self._target_sites = [names.site_name2id["target0"], names.site_name2id["target1"]]
        self._grip_body = names.body_name2id["robot0:gripper_link"]
        fingers = [names.joint_name2id[f"robot0:{s}_gripper_finger_joint"] for s in ("r", "l")]
        self._finger_qpos = m.jnt_qposadr[fingers]
        self._finger_qvel = m.jnt_dofadr[fingers]
        self._actuator_qpos = m.jnt_qposadr[m.actuator_trnid[:, 0]]
        cubes = [names.joint_name2id["object0:joint"], names.joint_name2id["object1:joint"]]
        self._cube_qpos = m.jnt_qposadr[cubes]
        self._cube_dof = m.jnt_dofadr[cubes]
        self._jac = np.zeros((3, 2, 3, m.nv))
        self._dt = self.n_substeps * m.opt.timestep

    def _reset_sim(self) -> bool:
        mujoco.mj_resetData(self.model, self.data)
        self.data.time = self.initial_time
        self.data.qpos[:] = self.initial_qpos
        self.data.qvel[:] = self.initial_qvel
        cubes, self.goal = self._sample_layout()
        for adr, pos in zip(self._cube_qpos, cubes, strict=True):
            self.data.qpos[adr : adr + 2] = pos[:2]
        mujoco.mj_forward(self.model, self.data)
        self._cube_start = self.data.site_xpos[self._cube_sites].copy()
        if self.task == "A1":  # cube 2's target is where it starts, exactly
            self.goal[3:] = self._cube_start[1]
        return True

    def place_on_target(self, cube: int) -> bool:
        """Move cube ``cube`` (0 or 1), at rest after a reset, onto its table target, unless the other cube
        stands within :data:`MIN_SEPARATION` of it (never in the ``"separated"`` layout). Returns whether it
        moved; call :meth:`_get_obs` for the new observation. (``envs.levers.PlacedStart``'s reset.)"""
        if cube not in (0, 1) or self.task == "A1" or (self.task == "T" and cube == 1):
            raise ValueError(f"cube {cube!r} has no table target to rest on in task {self.task}")
        target = self.goal[3 * cube : 3 * cube + 3]
        if np.linalg.norm(self._cube_start[1 - cube, :2] - target[:2]) < MIN_SEPARATION:
            return False
        adr = self._cube_qpos[cube]
        self.data.qpos[adr : adr + 2] = target[:2]
        mujoco.mj_forward(self.model, self.data)
        self._cube_start = self.data.site_xpos[self._cube_sites].copy()
        return True

    def grasp(self, cube: int) -> None:
        """Put cube ``cube`` (0 or 1), after a reset, between the gripper's fingers at the gripper's start and
        close them on it, the gripper held in place and the cube pinned while they close
        (:data:`GRASP_SUBSTEPS`); call :meth:`_get_obs` for the new observation. The fingers' actuators
        then keep squeezing only while the actions ask for closed fingers: holding on is the policy's to
        learn. (``envs.levers.GraspedStart``'s reset, after HER's pick-and-place episodes started from a
        grasped state, Andrychowicz et al. 2017.)"""
        if cube not in (0, 1):
            raise ValueError(f"cube must be 0 or 1, got {cube!r}")
        d, m = self.data, self.model
        pinned = np.concatenate([d.site_xpos[self._grip_site], [1.0, 0.0, 0.0, 0.0]])
        adr, dof = self._cube_qpos[cube], self._cube_dof[cube]
        d.qpos[self._finger_qpos] = OPEN_FINGER
        d.mocap_pos[0] = d.xpos[self._grip_body]
        d.mocap_quat[0] = _ROT_CTRL
        d.ctrl[:] = 0.0
        for _ in range(GRASP_SUBSTEPS):
            d.qpos[adr : adr + 7] = pinned
            d.qvel[dof : dof + 6] = 0.0
            mujoco.mj_step(m, d)
        d.qpos[adr : adr + 7] = pinned
        d.qvel[dof : dof + 6] = 0.0
        mujoco.mj_forward(m, d)
        self._cube_start = self.data.site_xpos[self._cube_sites].copy()

    def hover(self, cube: int, height: float) -> None:
        """Move the open gripper, after a reset, to rest ``height`` metres above cube ``cube``'s centre, the
        cubes pinned where they are while it moves (:data:`HOVER_SUBSTEPS`) and at rest at the end;
        call :meth:`_get_obs` for the new observation. (``envs.levers.HandoverStart``'s reset: the state a
        policy leaves itself in when it has released the cube it placed.)"""
        if cube not in (0, 1):
            raise ValueError(f"cube must be 0 or 1, got {cube!r}")
        d, m = self.data, self.model
        pins = [
            (adr, dof, d.qpos[adr : adr + 7].copy()) for adr, dof in zip(self._cube_qpos, self._cube_dof, strict=True)
        ]
        target = d.site_xpos[self._cube_sites[cube]] + np.array([0.0, 0.0, height])
        d.mocap_pos[0] = target + d.xpos[self._grip_body] - d.site_xpos[self._grip_site]  # the weld holds the body
        d.mocap_quat[0] = _ROT_CTRL
        d.qpos[self._finger_qpos] = OPEN_FINGER
        for _ in range(HOVER_SUBSTEPS):
            d.ctrl[:] = OPEN_FINGER
            for adr, dof, pose in pins:
                d.qpos[adr : adr + 7] = pose
                d.qvel[dof : dof + 6] = 0.0
            mujoco.mj_step(m, d)
        for adr, dof, pose in pins:
            d.qpos[adr : adr + 7] = pose
            d.qvel[dof : dof + 6] = 0.0
        mujoco.mj_forward(m, d)
        self._cube_start = self.data.site_xpos[self._cube_sites].copy()

    def _sample_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Draw cube start positions ``(2, 3)`` and targets ``(6,)`` from ``np_random``, by rejection.

        Every draw uses the same random numbers whatever the task, so a seed gives one cube layout for all.
        """
        centre = self.initial_gripper_xpos[:2]
        while True:
            xy = centre + self.np_random.uniform(-OBJ_RANGE, OBJ_RANGE, size=(4, 2))
            air = self.np_random.uniform(AIR_HEIGHT[0], self.air_cap)
            points = np.column_stack([xy, np.full(4, self.height_offset)])
            cube1, cube2, target1, target2 = points
            if self.task == "T":
                target2[2] += air
            elif self.task == "A1":
                target2[:] = cube2
                points = points[:3]
            gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)
            pairs = self.layout.apart(len(points))
            if np.all(gaps[pairs] >= MIN_SEPARATION):
                return np.stack([cube1, cube2]), np.concatenate([target1, target2])

    def _sample_goal(self) -> np.ndarray:
        # The targets are drawn with the cubes in _reset_sim (they must keep clear of each other).
        return self.goal.copy()

    def _set_action(self, action: np.ndarray) -> None:
        # As the Fetch base does, with cached ids: the fingers' position actuators track the current opening
        # plus the command; the mocap moves to the gripper plus 5 cm times the command, at a fixed rotation.
        self.data.ctrl[:] = self.data.qpos[self._actuator_qpos] + action[3]
        self.data.mocap_pos[0] = self.data.xpos[self._grip_body] + 0.05 * action[:3]
        self.data.mocap_quat[0] = self.data.xquat[self._grip_body] + _ROT_CTRL

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, float]]:
        """One control step (20 substeps). Non-finite or misshapen actions raise ``ValueError``."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        self._set_action(np.clip(action, -1.0, 1.0))
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        if self.render_mode == "human":
            self.render()
        obs = self._get_obs()
        dist = cube_distances(obs["achieved_goal"], self.goal)
        moved = np.linalg.norm(obs["achieved_goal"].reshape(2, 3) - self._cube_start, axis=-1)
        distance = float(_required(dist, self.task))
        info = {
            "is_success": float(distance < self.delta),
            "is_success_nominal": float(distance < NOMINAL_DELTA),
            "dist_cube1": float(dist[0]),
            "dist_cube2": float(dist[1]),
            "moved_cube1": float(moved[0]),
            "moved_cube2": float(moved[1]),
            "distance": distance,
        }
        reward = float(self.compute_reward(obs["achieved_goal"], self.goal, info))
        return obs, reward, False, False, info

    def _get_obs(self) -> dict[str, np.ndarray]:
        d = self.data
        grip_pos = d.site_xpos[self._grip_site]
        cube_pos = d.site_xpos[self._cube_sites]
        for jac, site in zip(self._jac, [self._grip_site, *self._cube_sites], strict=True):
            mujoco.mj_jacSite(self.model, d, jac[0], jac[1], site)
        vel = (self._jac @ d.qvel) * self._dt  # (site, [linear, angular], xyz), as the Fetch base computes
        grip_velp = vel[0, 0]
        obs = np.concatenate(
            [
                grip_pos,
                cube_pos.ravel(),
                (cube_pos - grip_pos).ravel(),
                d.qpos[self._finger_qpos],
                mat2euler(d.site_xmat[self._cube_sites].reshape(2, 3, 3)).ravel(),
                (vel[1:, 0] - grip_velp).ravel(),
                vel[1:, 1].ravel(),
                grip_velp,
                d.qvel[self._finger_qvel] * self._dt,
            ]
        )
        return {"observation": obs, "achieved_goal": cube_pos.ravel(), "desired_goal": self.goal.copy()}

    def _render_callback(self) -> None:
        for site, target in zip(self._target_sites, self.goal.reshape(2, 3), strict=True):
            self.model.site_pos[site] = target
        self.model.site_rgba[self._target_sites[1], 3] = 0.0 if self.task == "A1" else 1.0
        mujoco.mj_forward(self.model, self.data)
