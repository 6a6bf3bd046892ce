"""A scripted demonstrator for the two-cube tasks, and demonstration collection.

A state machine per cube (approach above it, descend, grasp, lift, carry, lower and release, or hold in the
air) that reads only the observation dict and acts through the env's 4-D action.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs import make_env
from envs.two_cube import (
    OBS_CUBE1_POS,
    OBS_CUBE2_POS,
    OBS_GRIP_POS,
    OBS_GRIPPER_STATE,
    check_task,
)

MAX_MOVE = 0.05
"""Metres the gripper target moves for an action of 1 (the Fetch base's scale)."""
APPROACH_HEIGHT = 0.08
CARRY_HEIGHT = 0.10
"""Height (m) above a cube's resting centre at which a held cube is carried across the table."""
OPEN_WIDTH = 0.035
"""Finger opening (m, each side) when open: 1 cm clear of a cube, narrow enough to spare its neighbour."""
CLOSE = -1.0
GRASP_STEPS = 5
RELEASE_STEPS = 5
GAIN = 1.0
FINE_GAIN = 0.5


def _move(delta: np.ndarray, gain: float = GAIN) -> np.ndarray:
    """Position part of an action that moves the gripper by ``gain`` times ``delta`` (metres), unclipped."""
    return gain * delta / MAX_MOVE


@dataclass(frozen=True)
class _Scene:
    """What one step of the state machine looks at, read from the observation dict."""

    grip: np.ndarray
    cube: np.ndarray
    target: np.ndarray
    finger: float
    carry_z: float
    in_air: bool

    def holding(self) -> bool:
        """Whether the cube is still between the fingers."""
        return bool(np.linalg.norm(self.cube - self.grip) < 0.03 and self.finger > 0.01)


class ScriptedDemonstrator:
    """Picks and places cube 1 on its table target, then (``A2``) cube 2 on its table target or (``T``)
    carries cube 2 to its air target and holds it there until the episode ends.

    :param task: ``"T"``, ``"A1"`` or ``"A2"``.
    """

    def __init__(self, task: str) -> None:
        self.task = check_task(task)
        self._cubes = 1 if task == "A1" else 2
        self._phases: dict[str, Callable[[_Scene], tuple[np.ndarray, float]]] = {
            "approach": self._approach,
            "descend": self._descend,
            "grasp": self._grasp,
            "lift": self._lift,
            "carry": self._carry,
            "lower": self._lower,
            "release": self._release,
            "retreat": self._retreat,
        }
        self.reset()

    @property
    def phase(self) -> str:
        """The current phase (``"idle"`` once every cube is done)."""
        return self._phase

    def reset(self) -> None:
        """Start a new episode (cube 1, first phase)."""
        self._cube = 0
        self._phase = "approach"
        self._timer = 0
        self._rest_z: float | None = None

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Action in ``[-1, 1]^4`` for an observation dict of a two-cube env."""
        if self._phase == "idle":
            return np.zeros(4, dtype=np.float32)
        o = obs["observation"]
        if self._rest_z is None:
            self._rest_z = float(min(o[OBS_CUBE1_POS][2], o[OBS_CUBE2_POS][2]))
        target = obs["desired_goal"][3 * self._cube : 3 * self._cube + 3]
        scene = _Scene(
            grip=o[OBS_GRIP_POS],
            cube=o[OBS_CUBE1_POS] if self._cube == 0 else o[OBS_CUBE2_POS],
            target=target,
            finger=float(np.mean(o[OBS_GRIPPER_STATE])),
            carry_z=max(float(target[2]), self._rest_z + CARRY_HEIGHT),
            in_air=self.task == "T" and self._cube == 1,
        )
        self._timer += 1
        pos, fingers = self._phases[self._phase](scene)
        return np.append(np.clip(pos, -1.0, 1.0), np.clip(fingers, -1.0, 1.0)).astype(np.float32)

    def _next(self, phase: str) -> None:
        self._phase = phase
        self._timer = 0

    def _open(self, scene: _Scene) -> float:
        # The finger actuators track the current opening plus the command, so this aims at OPEN_WIDTH.
        return OPEN_WIDTH - scene.finger

    def _approach(self, scene: _Scene) -> tuple[np.ndarray, float]:
        error = scene.cube + np.array([0.0, 0.0, APPROACH_HEIGHT]) - scene.grip
        if np.linalg.norm(error[:2]) < 0.004 and abs(error[2]) < 0.01:
            self._next("descend")
        return _move(error), self._open(scene)

    def _descend(self, scene: _Scene) -> tuple[np.ndarray, float]:
        error = scene.cube - scene.grip
        if abs(error[2]) < 0.006:
            self._next("grasp")
        return _move(error), self._open(scene)

    def _grasp(self, scene: _Scene) -> tuple[np.ndarray, float]:
        if self._timer >= GRASP_STEPS:
            self._next("lift")
        return _move(scene.cube - scene.grip), CLOSE

    def _lift(self, scene: _Scene) -> tuple[np.ndarray, float]:
        if not scene.holding():
            self._next("approach")
        elif scene.cube[2] > scene.carry_z - 0.01:
            self._next("carry")
        return _move(np.array([0.0, 0.0, scene.carry_z - scene.cube[2]])), CLOSE

    def _carry(self, scene: _Scene) -> tuple[np.ndarray, float]:
        # A table target is approached from above; an air target is reached directly and held there.
        goal = scene.target if scene.in_air else np.array([*scene.target[:2], scene.carry_z])
        error = goal - scene.cube
        if not scene.holding():
            self._next("approach")
        elif not scene.in_air and np.linalg.norm(error) < 0.005:
            self._next("lower")
        return _move(error), CLOSE

    def _lower(self, scene: _Scene) -> tuple[np.ndarray, float]:
        error = scene.target - scene.cube
        if not scene.holding():
            self._next("approach")
        elif np.linalg.norm(error[:2]) < 0.002 and abs(error[2]) < 0.003:
            self._next("release")
        return _move(error, FINE_GAIN), CLOSE

    def _release(self, scene: _Scene) -> tuple[np.ndarray, float]:
        if self._timer >= RELEASE_STEPS:
            self._next("retreat")
        return np.zeros(3), self._open(scene)

    def _retreat(self, scene: _Scene) -> tuple[np.ndarray, float]:
        assert self._rest_z is not None
        error = np.array([0.0, 0.0, self._rest_z + APPROACH_HEIGHT + 0.02 - scene.grip[2]])
        if abs(error[2]) < 0.01:
            self._cube += 1
            self._next("approach" if self._cube < self._cubes else "idle")
        return _move(error), self._open(scene)


def collect_demos(task: str, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Run the demonstrator for ``episodes`` full episodes (reset seeds ``seed``, ``seed + 1``, ...; a
    method's demonstrations take theirs from :func:`envs.seeds.demo_seeds`).

    :returns: ``obs (E, H+1, 40)``, ``achieved_goal (E, H+1, 6)``, ``desired_goal (E, H+1, 6)``,
        ``actions (E, H, 4)``, ``rewards (E, H)`` and ``success (E,)`` (at 0.5 cm, after the last step).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = make_env(task)
    demonstrator = ScriptedDemonstrator(task)
    keys = ("obs", "achieved_goal", "desired_goal", "actions", "rewards", "success")
    out: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        demonstrator.reset()
        steps = [obs]
        actions, rewards, done = [], [], False
        info: dict[str, Any] = {}
        while not done:
            action = demonstrator.act(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            steps.append(obs)
            actions.append(action)
            rewards.append(reward)
            done = terminated or truncated
        out["obs"].append(np.stack([s["observation"] for s in steps]))
        out["achieved_goal"].append(np.stack([s["achieved_goal"] for s in steps]))
        out["desired_goal"].append(np.stack([s["desired_goal"] for s in steps]))
        out["actions"].append(np.stack(actions))
        out["rewards"].append(np.asarray(rewards, dtype=np.float32))
        out["success"].append(np.asarray(bool(info["is_success_nominal"])))
    env.close()
    return {key: np.stack(value) for key, value in out.items()}


def demos_path(path: str | Path) -> Path:
    """Where :func:`save_demos` writes for ``path``: ``path`` itself when it ends in ``.npz``, else with ``.npz``
    added (as numpy adds it)."""
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def save_demos(path: str | Path, demos: dict[str, np.ndarray]) -> Path:
    """Write ``demos`` (from :func:`collect_demos`) to a compressed ``.npz`` file at :func:`demos_path` of
    ``path`` and return that path."""
    path = demos_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, allow_pickle=False, **demos)
    return path
