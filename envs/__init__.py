"""The two-cube task family (T, A1, A2): gymnasium ids, a factory and a rendering helper.

Importing this package registers ``TwoCube-{T,A1,A2}-v0`` and gymnasium-robotics' own envs. When
``MUJOCO_GL`` is unset it picks a headless OpenGL backend (EGL, else OSMesa) before MuJoCo is imported.
"""

from __future__ import annotations

import ctypes.util
import os

if "MUJOCO_GL" not in os.environ:
    _backend = "egl" if ctypes.util.find_library("EGL") else "osmesa"
    os.environ["MUJOCO_GL"] = _backend
    os.environ.setdefault("PYOPENGL_PLATFORM", _backend)

from collections.abc import Callable
from typing import Any

import farama_notifications
import gymnasium as gym
import numpy as np

# gymnasium-robotics prints an Adroit-env notice to stderr on every import (unrelated to Fetch): drop it.
farama_notifications.notifications.pop("gymnasium_robotics", None)
import gymnasium_robotics  # noqa: E402

from envs.two_cube import (  # noqa: E402
    CUBE_SWAP_GOAL,
    CUBE_SWAP_OBS,
    LAYOUTS,
    MOVED,
    NOMINAL_DELTA,
    OBS_CUBE1_POS,
    OBS_CUBE2_POS,
    OBS_DIM,
    OBS_GRIP_POS,
    REWARDS,
    SYMMETRIC_TASKS,
    TASKS,
    TwoCubeEnv,
    per_cube_reward,
    sparse_reward,
    success,
    task_distance,
)

MAX_EPISODE_STEPS = 150


def env_id(task: str) -> str:
    """The gymnasium id of a task of the family (``"TwoCube-A1-v0"`` for ``"A1"``)."""
    return f"TwoCube-{task}-v0"


ENV_IDS = tuple(env_id(task) for task in ("T", "A1", "A2"))


def task_of(name: str) -> str | None:
    """The task of the family that ``name`` names, as a task or as its env id; ``None`` for any other."""
    return name if name in TASKS else next((t for t in TASKS if env_id(t) == name), None)


gym.register_envs(gymnasium_robotics)
for _task, _env_id in zip(("T", "A1", "A2"), ENV_IDS, strict=True):
    if _env_id not in gym.registry:
        gym.register(
            id=_env_id,
            entry_point="envs.two_cube:TwoCubeEnv",
            kwargs={"task": _task},
            max_episode_steps=MAX_EPISODE_STEPS,
        )

__all__ = [
    "CUBE_SWAP_GOAL",
    "CUBE_SWAP_OBS",
    "ENV_IDS",
    "LAYOUTS",
    "MAX_EPISODE_STEPS",
    "MOVED",
    "NOMINAL_DELTA",
    "OBS_CUBE1_POS",
    "OBS_CUBE2_POS",
    "OBS_DIM",
    "OBS_GRIP_POS",
    "REWARDS",
    "SYMMETRIC_TASKS",
    "TASKS",
    "TwoCubeEnv",
    "env_id",
    "episode_steps",
    "gym_id",
    "make_env",
    "per_cube_reward",
    "render_frames",
    "sparse_reward",
    "success",
    "task_distance",
    "task_of",
]


def gym_id(task_or_env_id: str) -> str:
    """The gymnasium id of a task name (``"T"`` -> ``"TwoCube-T-v0"``) or of a registered id.

    :raises ValueError: (one line) when gymnasium has no such env.
    """
    name = env_id(task_or_env_id) if task_or_env_id in TASKS else task_or_env_id
    try:
        gym.spec(name)
    except gym.error.Error as exc:
        raise ValueError(
            f"unknown task or env id {task_or_env_id!r} (a task {', '.join(TASKS)} or a registered gymnasium id "
            f"such as FetchPush-v4): {exc}"
        ) from None
    return name


def episode_steps(task_or_env_id: str) -> int:
    """H, the episode length of a task or registered env (its ``max_episode_steps``), without making it."""
    spec = gym.spec(gym_id(task_or_env_id))
    return int(spec.max_episode_steps) if spec.max_episode_steps else MAX_EPISODE_STEPS


def make_env(task_or_env_id: str, **kwargs: Any) -> gym.Env:
    """Make an env from a task name (``"A1"``, ``"A2"``, ``"T"``) or any registered gymnasium id.

    :param task_or_env_id: a task of the family, or an id such as ``"TwoCube-T-v0"`` or ``"FetchPush-v4"``.
    :param kwargs: passed to :func:`gymnasium.make` (e.g. ``delta``, ``render_mode``).
    """
    return gym.make(gym_id(task_or_env_id), **kwargs)


def render_frames(env: gym.Env, policy_fn: Callable[[Any], np.ndarray], seed: int, every: int = 10) -> list[np.ndarray]:
    """Run one episode and return an RGB frame every ``every`` steps (first and last included).

    :param env: an env made with ``render_mode="rgb_array"``.
    :param policy_fn: maps an observation to an action.
    :param seed: reset seed of the episode.
    :param every: steps between frames.
    """
    obs, _ = env.reset(seed=seed)
    frames = [np.asarray(env.render())]
    step, done = 0, False
    while not done:
        obs, _, terminated, truncated, _ = env.step(policy_fn(obs))
        step += 1
        done = terminated or truncated
        if done or step % every == 0:
            frames.append(np.asarray(env.render()))
    return frames
