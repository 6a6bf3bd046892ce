"""SB3's ``HerReplayBuffer`` with HER's (baselines') reward semantics.

SB3 recomputes only the rewards of relabelled samples, through ``env_method`` on sub-env 0, and keeps the
stored reward of real ones. Under a curriculum that changes the task or delta, stored rewards go stale,
so here the reward of **every** sampled transition is recomputed at sample time by ``compute_reward``
(the env's own vectorised function, which reads the env's current task and delta), optionally plus a
potential-based shaping term. Relabelling itself (goal selection, 'future' with k) is SB3's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``compute_reward(next_achieved_goal, desired_goal) -> rewards`` over a batch."""
ShapingFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``shaping(observation, next_observation, desired_goal) -> F(s, s')`` added to the sparse reward."""


class CurriculumHerBuffer(HerReplayBuffer):
    """HER buffer whose sampled rewards always reflect the current task and delta.

    :param compute_reward: reward of a batch; set by the algorithm (``None`` falls back to sub-env 0).
    :param shaping: optional potential-based shaping term.
    Other parameters are ``HerReplayBuffer``'s; ``n_sampled_goal=0`` disables relabelling.
    """

    def __init__(
        self,
        *args: Any,
        compute_reward: RewardFn | None = None,
        shaping: ShapingFn | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.compute_reward = compute_reward
        self.shaping = shaping

    def _reward(self, next_ag: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if self.compute_reward is not None:
            return np.asarray(self.compute_reward(next_ag, goal), dtype=np.float32)
        assert self.env is not None
        return np.asarray(self.env.env_method("compute_reward", next_ag, goal, None, indices=[0])[0], np.float32)

    def sample(self, batch_size: int, env: Any = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """A batch of ``batch_size``: a fraction ``her_ratio`` relabelled, every reward recomputed."""
        is_valid = self.ep_length > 0
        if not np.any(is_valid):
            raise RuntimeError("Unable to sample before the end of the first episode.")
        sampled = np.random.choice(np.flatnonzero(is_valid), size=batch_size, replace=True)
        batch_idx, env_idx = np.unravel_index(sampled, is_valid.shape)

        obs = {k: v[batch_idx, env_idx] for k, v in self.observations.items()}
        next_obs = {k: v[batch_idx, env_idx] for k, v in self.next_observations.items()}
        n_virtual = int(self.her_ratio * batch_size)
        if n_virtual > 0:
            goals = obs["desired_goal"].copy()
            goals[:n_virtual] = self._sample_goals(batch_idx[:n_virtual], env_idx[:n_virtual])
            obs["desired_goal"] = goals
            next_obs["desired_goal"] = goals
        rewards = self._reward(next_obs["achieved_goal"], obs["desired_goal"])
        if self.shaping is not None:
            rewards = rewards + self.shaping(obs["observation"], next_obs["observation"], obs["desired_goal"])
        dones = self.dones[batch_idx, env_idx] * (1 - self.timeouts[batch_idx, env_idx])
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs.items()},
            actions=self.to_torch(self.actions[batch_idx, env_idx]),
            next_observations={k: self.to_torch(v) for k, v in next_obs.items()},
            dones=self.to_torch(dones).reshape(-1, 1),
            rewards=self.to_torch(rewards.reshape(-1, 1)),
        )

    def add_episode(self, episode: dict[str, np.ndarray]) -> None:
        """Add one stored episode (``obs, achieved_goal, desired_goal`` of length H+1, ``actions``, ``rewards``
        of length H), as the demonstration buffer of the demo method does. Needs ``n_envs == 1``."""
        horizon = len(episode["actions"])
        for t in range(horizon):
            o = {
                "observation": episode["obs"][t][None],
                "achieved_goal": episode["achieved_goal"][t][None],
                "desired_goal": episode["desired_goal"][t][None],
            }
            o2 = {
                "observation": episode["obs"][t + 1][None],
                "achieved_goal": episode["achieved_goal"][t + 1][None],
                "desired_goal": episode["desired_goal"][t + 1][None],
            }
            last = t == horizon - 1
            self.add(
                o,
                o2,
                episode["actions"][t][None],
                np.array([episode["rewards"][t]], dtype=np.float32),
                np.array([last]),
                [{"TimeLimit.truncated": last}],
            )
