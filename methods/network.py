"""The one network definition every method shares, and HER's observation normaliser.

Every method (the DDPG+HER family and PPO) uses ``NET_ARCH`` hidden layers with ``ACTIVATION`` and the
:class:`NormalizedGoalExtractor` in front of them, so the comparison of the paper's Fig. 1(d) is on one
network. The actor output is tanh-bounded (SB3's TD3/DDPG actor; PPO clips its Gaussian mean instead).
"""

from __future__ import annotations

from collections.abc import Iterable

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

NET_ARCH: list[int] = [256, 256, 256]
"""HER's hidden layers (baselines ``her/experiment/config.py``: 3 x 256)."""
ACTIVATION: type[nn.Module] = nn.ReLU


class RunningMeanStd:
    """HER's normaliser statistics (baselines ``her/normalizer.py``): running sums in float64.

    ``std = sqrt(max(eps^2, E[x^2] - E[x]^2))``, i.e. floored at ``eps``; this floor is what keeps a
    constant goal coordinate (a table-top target height) from being blown up for relabelled goals.
    Written by hand because SB3's ``RunningMeanStd`` has no floor and ``VecNormalize`` normalises each
    Dict key on its own (see REFERENCE.md).
    """

    def __init__(self, size: int, eps: float = 0.01) -> None:
        self.eps = eps
        self.sum = np.zeros(size)
        self.sumsq = np.zeros(size)
        self.count = 0

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.sum.shape[0])
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += x.shape[0]

    @property
    def mean(self) -> np.ndarray:
        return self.sum / max(self.count, 1)

    @property
    def std(self) -> np.ndarray:
        var = self.sumsq / max(self.count, 1) - np.square(self.mean)
        return np.sqrt(np.maximum(self.eps**2, var))


class FixedMeanStd(RunningMeanStd):
    """Statistics fixed in advance (e.g. from a task family's workspace): :meth:`update` leaves them be."""

    def __init__(self, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__(len(mean), eps=0.0)
        self._mean, self._std = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)

    def update(self, x: np.ndarray) -> None:
        pass

    @property
    def mean(self) -> np.ndarray:
        return self._mean

    @property
    def std(self) -> np.ndarray:
        return self._std


class GoalNormalizer:
    """HER's two statistics: one for the observation, one goal statistic fed by achieved and desired goals.
    :meth:`apply` writes them into every normaliser of a policy (online and target networks alike)."""

    def __init__(self, observation_space: gym.spaces.Dict, eps: float = 0.01) -> None:
        self.obs = RunningMeanStd(int(np.prod(observation_space["observation"].shape or ())), eps)
        self.goal = RunningMeanStd(int(np.prod(observation_space["desired_goal"].shape or ())), eps)

    def update(self, observations: dict[str, np.ndarray]) -> None:
        self.obs.update(observations["observation"])
        self.goal.update(observations["desired_goal"])
        self.goal.update(observations["achieved_goal"])

    def apply(self, policy: nn.Module) -> None:
        for ext in extractors(policy):
            ext.set_stats(self.obs, self.goal)


class NormalizedGoalExtractor(BaseFeaturesExtractor):
    """HER's input: ``concat(clip((o - mu_o) / sd_o), clip((g - mu_g) / sd_g))`` of observation and goal.

    The statistics are buffers (saved with the policy, exported with the actor), written by the algorithm
    through :meth:`set_stats`; one goal statistic serves achieved and desired goals, as in HER.
    """

    def __init__(self, observation_space: gym.spaces.Dict, clip: float = 5.0) -> None:
        obs_dim = int(np.prod(observation_space["observation"].shape or ()))
        goal_dim = int(np.prod(observation_space["desired_goal"].shape or ()))
        super().__init__(observation_space, features_dim=obs_dim + goal_dim)
        self.clip = clip
        self.obs_mean: th.Tensor
        self.obs_std: th.Tensor
        self.goal_mean: th.Tensor
        self.goal_std: th.Tensor
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))
        self.register_buffer("goal_mean", th.zeros(goal_dim))
        self.register_buffer("goal_std", th.ones(goal_dim))

    def set_stats(self, obs: RunningMeanStd, goal: RunningMeanStd) -> None:
        for name, value in (
            ("obs_mean", obs.mean),
            ("obs_std", obs.std),
            ("goal_mean", goal.mean),
            ("goal_std", goal.std),
        ):
            getattr(self, name).copy_(th.as_tensor(value, dtype=th.float32))

    def normalize(self, observation: th.Tensor, desired_goal: th.Tensor) -> th.Tensor:
        o = ((observation - self.obs_mean) / self.obs_std).clamp(-self.clip, self.clip)
        g = ((desired_goal - self.goal_mean) / self.goal_std).clamp(-self.clip, self.clip)
        return th.cat([o, g], dim=-1)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return self.normalize(observations["observation"].float(), observations["desired_goal"].float())


def extractors(module: nn.Module) -> Iterable[NormalizedGoalExtractor]:
    """Every normaliser inside a policy (online and target networks alike)."""
    return (m for m in module.modules() if isinstance(m, NormalizedGoalExtractor))


def policy_kwargs(on_policy: bool = False) -> dict:
    """SB3 ``policy_kwargs`` of the shared network, for off-policy (actor/critic) or PPO (pi/vf)."""
    arch: list[int] | dict[str, list[int]] = (
        {"pi": list(NET_ARCH), "vf": list(NET_ARCH)} if on_policy else list(NET_ARCH)
    )
    return {
        "net_arch": arch,
        "activation_fn": ACTIVATION,
        "features_extractor_class": NormalizedGoalExtractor,
        "share_features_extractor": True,
    }
