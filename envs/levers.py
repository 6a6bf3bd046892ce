"""Research levers of the two-cube family that change how training episodes start (not the paper's; off
unless a method's settings name them). Evaluation envs never carry them: they score the standard reset.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from envs.two_cube import (
    AIR_HEIGHT,
    AIR_TARGET_TASKS,
    GRASPED_START_TASKS,
    HANDOVER_CLEARANCE,
    HANDOVER_TASKS,
    HOVER_HEIGHT,
    PLACED_START_TASKS,
    TwoCubeEnv,
)

PLACED_CUBES = ("cube1", "either")
"""Which cube a placed start places (:class:`PlacedStart`'s ``cube``)."""


class StartLever(gym.Wrapper):
    """A reset lever of the two-cube family: with ``probability``, an episode of one of ``tasks`` is changed
    by :meth:`apply` right after the env's own reset. The draw comes from the env's own ``np_random`` after
    the layout's, so a seed gives the same layouts with the lever as without. Subclasses set ``setting``
    (the config field, for error messages) and ``tasks``, and write :meth:`apply`."""

    setting: str
    tasks: tuple[str, ...]

    def __init__(self, env: gym.Env, probability: float) -> None:
        super().__init__(env)
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"{self.setting} must be a probability in [0, 1], got {probability!r}")
        if not isinstance(env.unwrapped, TwoCubeEnv):
            raise ValueError(f"{self.setting} applies to the two-cube tasks only, not {env.unwrapped}")
        self.probability = float(probability)

    def apply(self, base: TwoCubeEnv) -> bool:
        """Change the freshly reset ``base``; return whether it changed (then the observation is redrawn)."""
        raise NotImplementedError

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        base: Any = self.env.unwrapped
        if self.probability > 0.0 and base.task in self.tasks and base.np_random.random() < self.probability:
            if self.apply(base):
                obs = base._get_obs()
        return obs, info


class PlacedStart(StartLever):
    """With ``probability``, an ``A2`` or ``T`` episode starts with one cube already resting on its target,
    leaving the other to place: a reset to the midway state of a demonstration (after Nair et al. 2018's
    resets to demo states). ``cube``: ``"cube1"``, or ``"either"``, after Lanier et al.'s resets with some
    blocks placed: on ``A2`` cube 1 or cube 2 at random; on ``T`` cube 1 (an air target holds no cube).

    A cube whose target lies on the other cube stays where it is; a seed gives the same episodes as before
    this was a wrapper.
    """

    setting, tasks = "placed_start", PLACED_START_TASKS

    def __init__(self, env: gym.Env, probability: float, cube: str = "cube1") -> None:
        if cube not in PLACED_CUBES:
            raise ValueError(f"unknown placed_cube {cube!r}: expected one of {PLACED_CUBES}")
        super().__init__(env, probability)
        self.cube = cube

    def apply(self, base: TwoCubeEnv) -> bool:
        cube = int(base.np_random.integers(2)) if self.cube == "either" and base.task == "A2" else 0
        return base.place_on_target(cube)


class GraspedStart(StartLever):
    """With ``probability``, a ``T`` episode starts with cube 2, the one bound for the air, held in the
    closed gripper at the gripper's start (``TwoCubeEnv.grasp``): the lifting that an air target needs is
    then seen from the first step, as in HER's pick-and-place, where half the training episodes started
    from a recorded grasped state (Andrychowicz et al. 2017). Other tasks reset as they do. Inside it, a
    placed start draws first."""

    setting, tasks = "grasped_start", GRASPED_START_TASKS

    def apply(self, base: TwoCubeEnv) -> bool:
        base.grasp(1)
        return True


class HandoverStart(StartLever):
    """With ``probability``, a ``T`` episode starts at the handover: cube 1 resting on its target and the open
    gripper at rest above it (``TwoCubeEnv.hover``, at a height drawn from :data:`HOVER_HEIGHT`), cube 2 where
    the layout put it. That is where the recipe's greedy T policies stop in 15-40% of their evaluation
    episodes, their critics valuing staying, lifting and their own action alike and lower than any return
    (``tatd probe handover``): noisy training episodes pass through it without resting there, so the
    critic has not learnt it. A placed start (``PlacedStart``) leaves the gripper at its start instead. Where
    cube 2 stands within :data:`HANDOVER_CLEARANCE` of cube 1's target (an open finger would start inside it) the
    reset is the plain one. Other tasks reset as they do; inside it, a placed start and an air target draw first."""

    setting, tasks = "handover_start", HANDOVER_TASKS

    def apply(self, base: TwoCubeEnv) -> bool:
        if np.linalg.norm(base._cube_start[1, :2] - base.goal[:2]) < HANDOVER_CLEARANCE or not base.place_on_target(0):
            return False
        base.hover(0, float(base.np_random.uniform(*HOVER_HEIGHT)))
        return True


class AirTarget(StartLever):
    """With ``probability``, an ``A2`` episode has cube 2's target lifted into the air by a height drawn as
    ``T`` draws one (uniform over ``AIR_HEIGHT``), over the same layout: T's goal inside A2, as
    FetchPickAndPlace puts half its targets in the air. Without it the networks meet an air target first
    when T begins, and it turns the A2 policy's cube 1 skill off (``tatd probe cubes``'s "T goals", which
    are A2 episodes under this wrapper at probability 1). Over a placed start of cube 2 (``placed_cube =
    "either"``) the target is lifted above the placed cube. Other tasks reset as they do."""

    setting, tasks = "air_target", AIR_TARGET_TASKS

    def apply(self, base: TwoCubeEnv) -> bool:
        base.goal[5] += base.np_random.uniform(*AIR_HEIGHT)
        return True
