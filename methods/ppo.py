"""PPO (Schulman et al. 2017) on the sparse reward of T: SB3's PPO on the shared network and normaliser."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from methods import checks
from methods.base import RETIRED_THREADS, Budget, CheckpointFn, Method, Policy, without_temp_logs
from methods.callbacks import TrainingCallbacks
from methods.her_family import horizon
from methods.network import GoalNormalizer, policy_kwargs
from methods.policy import SB3Policy


@dataclass(frozen=True)
class PPOConfig:
    """Settings of PPO (SB3's defaults where not stated)."""

    n_envs: int = 8
    """Vectorised envs."""
    episodes_per_env: int = 2
    """Episodes per env per rollout (n_steps = episodes_per_env * H)."""
    batch_size: int = 256
    """Minibatch size."""
    n_epochs: int = 10
    """Epochs per rollout."""
    learning_rate: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.0
    """Discount; 0 means ``1 - 1/H``."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_range: float = 0.2
    """PPO clip range."""
    ent_coef: float = 0.0
    """Entropy bonus."""
    norm_eps: float = 0.01
    """Floor of the normaliser's std (the same normaliser as the DDPG core)."""
    RETIRED: ClassVar[Mapping[str, tuple[Any, str]]] = RETIRED_THREADS
    """Fields removed after committed results (see ``HerConfig.RETIRED``)."""

    def __post_init__(self) -> None:
        checks.integers(self, 1, "n_envs", "episodes_per_env", "n_epochs")
        checks.integers(self, 2, "batch_size")  # SB3 normalises the advantages over a minibatch
        checks.positive(self, "learning_rate", "clip_range", "norm_eps")
        checks.within(self, "gamma", 0.0, 1.0, open_high=True)
        checks.within(self, "gae_lambda", 0.0, 1.0)
        checks.non_negative(self, "ent_coef")


class NormalizerCallback(BaseCallback):
    """HER's normaliser for PPO: statistics of the steps of a rollout apply from the next rollout on, so
    the log-probabilities of a rollout and its update see the same inputs."""

    def __init__(self, eps: float) -> None:
        super().__init__()
        self.eps = eps
        self.pending: list[dict[str, np.ndarray]] = []

    def _on_training_start(self) -> None:
        self.normalizer = GoalNormalizer(self.model.observation_space, self.eps)  # type: ignore[arg-type]

    def _on_step(self) -> bool:
        self.pending.append(self.locals["new_obs"])
        return True

    def _on_rollout_start(self) -> None:
        if not self.pending:
            return
        for obs in self.pending:
            self.normalizer.update(obs)
        self.pending.clear()
        self.normalizer.apply(self.model.policy)


class PPOMethod(Method):
    """SB3 PPO directly on T at the nominal delta, sparse reward."""

    name: ClassVar[str] = "ppo"
    description: ClassVar[str] = "PPO (SB3) on T with the sparse reward, shared network and normaliser"
    Config: ClassVar[type] = PPOConfig
    defaults: ClassVar[Mapping[str, Any]] = {}
    config: PPOConfig

    def cycle_steps(self, task: str) -> int:
        """One rollout: ``episodes_per_env`` episodes of H steps on each of the ``n_envs`` envs."""
        return self.config.episodes_per_env * envs.episode_steps(task) * self.config.n_envs

    def train(
        self,
        task: str,
        budget: Budget,
        seed: int,
        *,
        on_checkpoint: CheckpointFn | None = None,
        workdir: str | Path | None = None,
    ) -> Policy:
        cfg = self.config
        env_id = envs.gym_id(task)
        vec_env = make_vec_env(
            envs.make_env,
            n_envs=cfg.n_envs,
            seed=seed,
            vec_env_cls=DummyVecEnv,
            env_kwargs={"task_or_env_id": env_id},
        )
        H = horizon(vec_env)
        model = PPO(
            "MultiInputPolicy",
            vec_env,
            learning_rate=cfg.learning_rate,
            n_steps=cfg.episodes_per_env * H,
            batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs,
            gamma=cfg.gamma or 1.0 - 1.0 / H,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_range,
            ent_coef=cfg.ent_coef,
            policy_kwargs=policy_kwargs(on_policy=True),
            tensorboard_log=self.tensorboard_log,
            seed=seed,
            device="cpu",
        )
        without_temp_logs(model)
        training = TrainingCallbacks(
            budget.eval_interval, on_checkpoint, task=task, before=[NormalizerCallback(cfg.norm_eps)]
        )
        model.learn(budget.total_steps, callback=training)
        self.model, self.history = model, training.history
        return SB3Policy(model.policy)
