"""SB3's ``HerReplayBuffer`` with HER's (baselines') reward semantics.

SB3 recomputes only the rewards of relabelled samples, through ``env_method`` on sub-env 0, and keeps the
stored reward of real ones. Under a curriculum that changes the task or delta, stored rewards go stale,
so here the reward of **every** sampled transition is recomputed at sample time by ``compute_reward``
(the env's own vectorised function, which reads the env's current task and delta), optionally plus a
potential-based shaping term. Relabelling itself (goal selection, 'future' with k) is SB3's; what a relabelled
goal is made of, and any change to a sampled batch, are strategies handed in (:class:`GoalRelabel`,
:class:`BatchTransform`).

Speed and memory (same samples as SB3's sampler for the same NumPy random state):

- observations are stored as float32 (the networks' dtype), half of SB3's float64 for the env's spaces;
- the indices of sampleable transitions (``ep_length > 0``) are computed once after the buffer changes,
  over the filled rows only, not by a scan of the whole ``buffer_size x n_envs`` array on every sample;
- each sampled array is gathered once and handed to torch without another copy;
- SB3's per-transition ``infos`` array (a million empty dicts) is dropped unless ``copy_info_dict``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch as th
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``compute_reward(next_achieved_goal, desired_goal) -> rewards`` over a batch."""
ShapingFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``shaping(observation, next_observation, desired_goal) -> F(s, s')`` added to the sparse reward."""


class GoalRelabel(Protocol):
    """A relabelling strategy: the goals of relabelled samples from their ``real`` desired goals and the
    ``future`` achieved goals SB3's 'future' strategy drew for them (same shape, one row per sample)."""

    def __call__(self, real: np.ndarray, future: np.ndarray) -> np.ndarray: ...


class BatchTransform(Protocol):
    """A strategy applied to a sampled batch in place (fresh gathers), before its rewards are computed."""

    def __call__(self, obs: dict[str, np.ndarray], next_obs: dict[str, np.ndarray]) -> None: ...


@dataclass(frozen=True)
class PerSliceRelabel:
    """Multi-criteria relabelling (Lanier et al. 2019): the goal is cut into ``slices`` equal slices (one per
    object) and each slice of a relabelled sample independently keeps its real value with probability
    ``keep_real``, else takes the future achieved slice (one future index per sample). While ``when()`` is
    false (e.g. a task whose reward counts one slice), HER's whole-goal relabelling."""

    slices: int
    keep_real: float = 0.5
    when: Callable[[], bool] | None = None

    def __post_init__(self) -> None:
        if self.slices < 1 or not 0.0 <= self.keep_real <= 1.0:
            raise ValueError(f"need slices >= 1 and keep_real in [0, 1], got {self.slices}, {self.keep_real}")

    def __call__(self, real: np.ndarray, future: np.ndarray) -> np.ndarray:
        if self.slices == 1 or (self.when is not None and not self.when()):
            return future
        n, dim = future.shape
        if dim % self.slices:
            raise ValueError(f"goal of size {dim} does not split into {self.slices} slices")
        keep = np.random.random_sample((n, self.slices)) < self.keep_real
        keep = np.repeat(keep, dim // self.slices, axis=1)
        return np.where(keep, real, future).astype(future.dtype, copy=False)


@dataclass(frozen=True)
class SwapSlots:
    """Object symmetry: each sampled transition, with ``probability`` and while ``when()`` holds, has its
    observations permuted by ``obs_perm`` and its goals by ``goal_perm`` (e.g. two cubes' slots exchanged)."""

    probability: float
    obs_perm: np.ndarray
    goal_perm: np.ndarray
    when: Callable[[], bool] = lambda: True

    def __call__(self, obs: dict[str, np.ndarray], next_obs: dict[str, np.ndarray]) -> None:
        if self.probability <= 0.0 or not self.when():
            return
        rows = np.flatnonzero(np.random.random_sample(len(obs["observation"])) < self.probability)
        for batch in (obs, next_obs):
            batch["observation"][rows] = batch["observation"][rows][:, self.obs_perm]
            for key in ("achieved_goal", "desired_goal"):
                batch[key][rows] = batch[key][rows][:, self.goal_perm]


@dataclass(frozen=True)
class RedrawColumn:
    """Goals from the task's own distribution, as RIG relabels with goals drawn from its prior (Nair, Pong et
    al. 2018): each sampled transition, with ``probability`` and while ``when()`` holds, has ``column`` of its
    desired goal (the observation's and the next observation's alike) redrawn uniformly within ``bounds()``,
    read at sample time (e.g. a cube's target height, within a schedule's cap). Draws nothing while ``when()``
    is false."""

    probability: float
    column: int
    bounds: Callable[[], tuple[float, float]]
    when: Callable[[], bool] = lambda: True

    def __call__(self, obs: dict[str, np.ndarray], next_obs: dict[str, np.ndarray]) -> None:
        if self.probability <= 0.0 or not self.when():
            return
        rows = np.flatnonzero(np.random.random_sample(len(obs["desired_goal"])) < self.probability)
        low, high = self.bounds()
        values = np.random.uniform(low, high, size=len(rows))
        for batch in (obs, next_obs):
            batch["desired_goal"][rows, self.column] = values


class CurriculumHerBuffer(HerReplayBuffer):
    """HER buffer whose sampled rewards always reflect the current task and delta.

    :param compute_reward: reward of a batch; set by the algorithm (``None`` falls back to sub-env 0).
    :param shaping: optional potential-based shaping term.
    :param obs_dtype: storage dtype of floating-point observations (float32; ``None``: the space's dtype).
    :param relabel: how a relabelled sample's goal is made from its real goal and the future achieved goal
        SB3 drew for it (a :class:`GoalRelabel`); ``None``: HER's, the future achieved goal whole.
    :param transforms: :class:`BatchTransform` strategies applied in order to every sampled batch, in place,
        before its rewards are computed (e.g. :class:`SwapSlots`).
    Other parameters are ``HerReplayBuffer``'s; ``n_sampled_goal=0`` disables relabelling.
    """

    def __init__(
        self,
        *args: Any,
        compute_reward: RewardFn | None = None,
        shaping: ShapingFn | None = None,
        obs_dtype: type | None = np.float32,
        relabel: GoalRelabel | None = None,
        transforms: Sequence[BatchTransform] = (),
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.relabel = relabel
        self.transforms = list(transforms)
        self.compute_reward = compute_reward
        self.shaping = shaping
        if obs_dtype is not None:  # np.zeros pages are not touched yet: replacing them costs no memory
            for store in (self.observations, self.next_observations):
                for key, array in store.items():
                    if np.issubdtype(array.dtype, np.floating) and array.dtype != obs_dtype:
                        store[key] = np.zeros(array.shape, dtype=obs_dtype)
        if not self.copy_info_dict:  # never read nor written then
            self.infos = np.empty((0, self.n_envs), dtype=object)
        self._valid: np.ndarray | None = None

    # -- the sampleable transitions, cached until the buffer changes ----------------------------------
    def valid_indices(self) -> np.ndarray:
        """Flat indices (``row * n_envs + env``) of transitions in complete episodes, as SB3's
        ``np.flatnonzero(ep_length > 0)``; rows past ``pos`` of a buffer not yet full hold none."""
        if self._valid is None:
            rows = self.buffer_size if self.full else self.pos
            self._valid = np.flatnonzero(self.ep_length[:rows] > 0)
        return self._valid

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        self._valid = None
        super().add(obs, next_obs, action, reward, done, infos)

    def reset(self) -> None:
        """Empty the buffer (SB3's ``reset`` leaves old episodes sampleable through ``ep_length``)."""
        super().reset()
        self.ep_length[:] = 0
        self._current_ep_start[:] = 0
        self._valid = None

    def truncate_last_trajectory(self) -> None:
        self._valid = None
        super().truncate_last_trajectory()

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._valid = None

    def _reward(self, next_ag: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if self.compute_reward is not None:
            return np.asarray(self.compute_reward(next_ag, goal), dtype=np.float32)
        assert self.env is not None
        return np.asarray(self.env.env_method("compute_reward", next_ag, goal, None, indices=[0])[0], np.float32)

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        """A freshly gathered array as a tensor, without a copy on the CPU."""
        return th.from_numpy(np.ascontiguousarray(array)).to(self.device)

    def sample(self, batch_size: int, env: Any = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """A batch of ``batch_size``: a fraction ``her_ratio`` relabelled, every reward recomputed."""
        valid = self.valid_indices()
        if len(valid) == 0:
            raise RuntimeError("Unable to sample before the end of the first episode.")
        sampled = np.random.choice(valid, size=batch_size, replace=True)
        batch_idx, env_idx = np.unravel_index(sampled, self.ep_length.shape)

        def gather(array: np.ndarray) -> np.ndarray:  # one gather on the flat (row * env) view
            return np.take(array.reshape(-1, *array.shape[2:]), sampled, axis=0)

        obs = {k: gather(v) for k, v in self.observations.items()}
        next_obs = {k: gather(v) for k, v in self.next_observations.items()}
        n_virtual = int(self.her_ratio * batch_size)
        goals = obs["desired_goal"]
        if n_virtual > 0:
            future = self._sample_goals(batch_idx[:n_virtual], env_idx[:n_virtual])
            goals[:n_virtual] = future if self.relabel is None else self.relabel(goals[:n_virtual], future)
            next_obs["desired_goal"] = goals.copy()
        for transform in self.transforms:
            transform(obs, next_obs)
        goals = obs["desired_goal"]
        rewards = self._reward(next_obs["achieved_goal"], goals)
        if self.shaping is not None:
            rewards = rewards + self.shaping(obs["observation"], next_obs["observation"], goals)
        dones = gather(self.dones) * (1 - gather(self.timeouts))
        return DictReplayBufferSamples(
            observations={k: self._tensor(v) for k, v in obs.items()},
            actions=self._tensor(gather(self.actions)),
            next_observations={k: self._tensor(v) for k, v in next_obs.items()},
            dones=self._tensor(dones).reshape(-1, 1),
            rewards=self._tensor(rewards.astype(np.float32, copy=False)).reshape(-1, 1),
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
