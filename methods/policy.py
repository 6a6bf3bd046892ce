"""The :class:`~methods.base.Policy` of every method: an SB3 policy behind the suite's interface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from methods.base import Obs, Policy
from methods.network import NormalizedGoalExtractor

_KEYS = ("observation", "achieved_goal", "desired_goal")


class _Exported(nn.Module):
    """``(observation, desired_goal) -> action``: normaliser and deterministic actor, for TorchScript."""

    def __init__(self, policy: BasePolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, observation: th.Tensor, desired_goal: th.Tensor) -> th.Tensor:
        goal_stub = th.zeros_like(desired_goal)
        obs = {"observation": observation, "achieved_goal": goal_stub, "desired_goal": desired_goal}
        if isinstance(self.policy, TD3Policy):
            return self.policy.actor(obs)
        assert isinstance(self.policy, ActorCriticPolicy)
        features = self.policy.extract_features(obs)
        assert isinstance(features, th.Tensor)
        latent = self.policy.mlp_extractor.forward_actor(features)
        return self.policy.action_net(latent).clamp(-1.0, 1.0)


class SB3Policy(Policy):
    """A trained SB3 policy (TD3/DDPG actor or PPO actor-critic) with its normaliser inside."""

    def __init__(self, policy: BasePolicy) -> None:
        self.policy = policy

    def act(self, obs: Obs, deterministic: bool = True) -> np.ndarray:
        action, _ = self.policy.predict({k: np.asarray(obs[k]) for k in _KEYS}, deterministic=deterministic)
        return np.clip(action, -1.0, 1.0)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        self.policy.save(str(tmp))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> SB3Policy:
        data = th.load(str(path), map_location="cpu", weights_only=False)
        policy_cls = TD3Policy if "actor.mu.0.weight" in data["state_dict"] else ActorCriticPolicy
        return cls(policy_cls.load(str(path), device="cpu"))

    def export_torchscript(self, path: str | Path) -> Path:
        path = Path(path)
        ext = next(m for m in self.policy.modules() if isinstance(m, NormalizedGoalExtractor))
        example = (th.zeros(1, ext.obs_mean.shape[0]), th.zeros(1, ext.goal_mean.shape[0]))
        module = _Exported(self.policy.to("cpu")).eval()
        with th.no_grad():
            scripted = th.jit.trace(module, example)
        scripted.save(str(path))
        return path
