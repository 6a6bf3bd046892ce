"""Research levers of the two-cube family that change how training episodes start (not the paper's; off
unless a method's settings name them). Evaluation envs never carry them: they score the standard reset.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from envs.two_cube import GRASPED_START_TASKS, PLACED_START_TASKS, TwoCubeEnv

PLACED_CUBES = ("cube1", "either")
"""Which cube a placed start places (:class:`PlacedStart`'s ``cube``)."""


class PlacedStart(gym.Wrapper):
    """With ``probability``, an ``A2`` or ``T`` episode starts with one cube already resting on its target,
    leaving the other to place: a reset to the midway state of a demonstration (after Nair et al. 2018's
    resets to demo states). ``cube``: ``"cube1"``, or ``"either"``, after Lanier et al.'s resets with some
    blocks placed: on ``A2`` cube 1 or cube 2 at random; on ``T`` cube 1 (an air target holds no cube).

    The draws come from the env's own ``np_random`` right after its layout's, so a seed gives the same
    episodes as before this was a wrapper; a cube whose target lies on the other cube stays where it is.
    """

    def __init__(self, env: gym.Env, probability: float, cube: str = "cube1") -> None:
        super().__init__(env)
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"placed_start must be a probability in [0, 1], got {probability!r}")
        if cube not in PLACED_CUBES:
            raise ValueError(f"unknown placed_cube {cube!r}: expected one of {PLACED_CUBES}")
        if not isinstance(env.unwrapped, TwoCubeEnv):
            raise ValueError(f"placed_start applies to the two-cube tasks only, not {env.unwrapped}")
        self.probability = float(probability)
        self.cube = cube

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        base: Any = self.env.unwrapped
        if self.probability > 0.0 and base.task in PLACED_START_TASKS and base.np_random.random() < self.probability:
            cube = int(base.np_random.integers(2)) if self.cube == "either" and base.task == "A2" else 0
            if base.place_on_target(cube):
                obs = base._get_obs()
        return obs, info


class GraspedStart(gym.Wrapper):
    """With ``probability``, a ``T`` episode starts with cube 2, the one bound for the air, held in the
    closed gripper at the gripper's start (``TwoCubeEnv.grasp``): the lifting that an air target needs is
    then seen from the first step, as in HER's pick-and-place, where half the training episodes started
    from a recorded grasped state (Andrychowicz et al. 2017). Other tasks reset as they do.

    The draw comes from the env's own ``np_random`` after the layout's (and a placed start's, if that
    wrapper is inside this one), so a seed gives the same layouts with the lever as without.
    """

    def __init__(self, env: gym.Env, probability: float) -> None:
        super().__init__(env)
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"grasped_start must be a probability in [0, 1], got {probability!r}")
        if not isinstance(env.unwrapped, TwoCubeEnv):
            raise ValueError(f"grasped_start applies to the two-cube tasks only, not {env.unwrapped}")
        self.probability = float(probability)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        base: Any = self.env.unwrapped
        if self.probability > 0.0 and base.task in GRASPED_START_TASKS and base.np_random.random() < self.probability:
            base.grasp(1)
            obs = base._get_obs()
        return obs, info
