"""THE evaluation routine of the suite: every method is scored by this code, on the same seeded episodes.

Success of an episode is ``info["is_success_nominal"]`` at its last step (the two-cube envs report success
at the nominal 0.5 cm there whatever their training difficulty), falling back to ``info["is_success"]`` for
envs without it (gymnasium-robotics' Fetch tasks), as HER's own evaluation counts it. The policy acts
deterministically on a batch of env copies stepped in lockstep; episode ``i`` is reset with ``seed + i``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from envs import NOMINAL_DELTA
from methods.base import Policy

EnvFactory = Callable[..., gym.Env]
"""``factory(env_id_or_task) -> env``."""

NOMINAL_KEY = "is_success_nominal"
"""Info key of success at the nominal threshold (0.5 cm) in the two-cube envs."""

BATCH = 10
"""Env copies stepped together (episodes are evaluated in groups of this size)."""

LOOSE_DELTA = 0.05
"""A diagnostic threshold (5 cm, the curriculum's start and Fetch's own): ``success_5cm`` shows a policy
that moves the cube to its target without the nominal precision. Never a score."""

Diagnose = Callable[[list[dict[str, Any]]], dict[str, float]]
"""A task family's diagnostics: the last-step infos of a set of episodes -> named numbers (never scores).
An env class offers its family's as ``episode_diagnostics`` (the two-cube family: the cube distances)."""


def family_diagnostics(env: gym.Env) -> Diagnose | None:
    """The ``episode_diagnostics`` of ``env``'s class (its task family), if it has any."""
    return getattr(type(env.unwrapped), "episode_diagnostics", None)


@dataclass
class Episode:
    """One evaluation episode, as :func:`_run_group` records it."""

    seed: int
    """Reset seed of the episode."""
    first_obs: Any
    """Observation after the reset (the goal and the object's start, on goal envs)."""
    last_obs: Any = None
    """Observation after the last step."""
    last_info: dict[str, Any] = field(default_factory=dict)
    """Info of the last step (success keys, and the per-cube distances on the two-cube envs)."""
    success: float = 0.0
    """Success at the last step (:func:`episode_success`)."""
    total_return: float = 0.0
    """Sum of rewards."""
    length: int = 0
    """Steps taken."""
    distance: float = float("nan")
    """Last-step goal distance (:func:`final_distance`); NaN on envs without goals."""
    done: bool = False
    """Whether the episode has ended."""


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """An env for a two-cube task name or id (``envs.make_env``) or any registered gymnasium id.

    :param kwargs: passed on to the env (e.g. ``render_mode="rgb_array"``).
    """
    import envs

    if env_id not in gym.envs.registry and env_id not in getattr(envs, "TASKS", ()):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    return envs.make_env(env_id, **kwargs)


def configure(env: gym.Env, task: str | None, delta: float | None) -> None:
    """Set the task and difficulty of a two-cube env; envs without ``set_difficulty`` keep their own."""
    base = env.unwrapped
    if task is not None and hasattr(base, "set_task"):
        base.set_task(task)
    if delta is not None and hasattr(base, "set_difficulty"):
        base.set_difficulty(delta)


class Evaluator:
    """Holds env copies of one env id so that repeated evaluations (one per checkpoint) reuse them."""

    def __init__(self, env_id: str, batch: int = BATCH, factory: EnvFactory = make_env) -> None:
        self.env_id = env_id
        """Env id or two-cube task name the copies were made for."""
        self.factory = factory
        """Makes one env copy."""
        self.batch = batch
        """How many copies step together."""
        self.envs: list[gym.Env] = []
        """The copies made so far."""
        self.diagnose: Diagnose | None = None
        """The task family's diagnostics (:func:`family_diagnostics`), known once a copy exists."""

    def _copies(self, n: int) -> list[gym.Env]:
        while len(self.envs) < n:
            self.envs.append(self.factory(self.env_id))
            self.diagnose = family_diagnostics(self.envs[0])
        return self.envs[:n]

    def summarise(self, records: list[Episode]) -> dict[str, float]:
        """:func:`summarise` of episodes run here, with the family's diagnostics."""
        return summarise(records, self.diagnose)

    def episodes(
        self,
        policy: Policy,
        episodes: int,
        seed: int,
        *,
        task: str | None = None,
        delta: float = NOMINAL_DELTA,
        success_key: str = NOMINAL_KEY,
    ) -> list[Episode]:
        """Run ``episodes`` deterministic episodes seeded ``seed + i`` and return one record per episode."""
        if episodes <= 0:
            raise ValueError(f"episodes must be positive, got {episodes}")
        records: list[Episode] = []
        for start in range(0, episodes, self.batch):
            group = self._copies(min(self.batch, episodes - start))
            for env in group:
                configure(env, task, delta)
            records += _run_group(policy, group, [seed + start + i for i in range(len(group))], success_key)
        return records

    def close(self) -> None:
        """Close every copy."""
        for env in self.envs:
            env.close()
        self.envs = []


def summarise(records: list[Episode], diagnose: Diagnose | None = None) -> dict[str, float]:
    """The scores of a set of episodes (see :func:`evaluate`), a pure function of their records, and the
    diagnostics ``diagnose`` (a task family's) draws from their last-step infos."""
    distances = np.array([e.distance for e in records])
    goals = not np.isnan(distances).any()  # NaN: an env without goals, where no distance exists
    return {
        "success": float(np.mean([e.success for e in records])),
        "mean_return": float(np.mean([e.total_return for e in records])),
        "mean_length": float(np.mean([e.length for e in records])),
        "episodes": float(len(records)),
        "final_distance": float(np.median(distances)),
        "success_5cm": float(np.mean(distances < LOOSE_DELTA)) if goals else float("nan"),
        **(diagnose([e.last_info for e in records]) if diagnose is not None and records else {}),
    }


CHECKPOINT_KEYS = ("success", "mean_return", "final_distance", "success_5cm")
"""What a checkpoint records of any evaluation, on the evaluation task and (``_stage``) on the stage; the
task family's diagnostics follow."""

_NOT_RECORDED = ("mean_length", "episodes")


class CheckpointEvaluator:
    """How a checkpoint is scored, by the runner and by ``tatd train`` alike: success at ``delta`` (the
    nominal 0.5 cm) on the evaluation task, and on the current curriculum stage, the number that ends a
    stage early. Two sets of env copies: one stays on the evaluation task, one follows the stage."""

    def __init__(self, eval_task: str, episodes: int, seed: int, delta: float = NOMINAL_DELTA) -> None:
        self.eval_task, self.episodes, self.seed, self.delta = eval_task, episodes, seed, delta
        self.main, self.staged = Evaluator(eval_task), Evaluator(eval_task)

    def __call__(self, policy: Policy, stage: str | None, training_delta: float | None = None) -> dict[str, float]:
        """:data:`CHECKPOINT_KEYS` and the family's diagnostics on the evaluation task, and their ``_stage``
        twins for ``stage`` (the same when it is the evaluation task or ``None``). With the curriculum's
        ``training_delta``, also ``success_delta_stage``: the stage's episodes within that delta at their
        last step (a curriculum may step delta on it; never a score)."""
        main_records = self.main.episodes(policy, self.episodes, self.seed, task=None, delta=self.delta)
        main = on_stage = self.main.summarise(main_records)
        stage_records = main_records
        if stage not in (None, self.eval_task):
            stage_records = self.staged.episodes(policy, self.episodes, self.seed, task=stage, delta=self.delta)
            on_stage = self.staged.summarise(stage_records)
        keys = [k for k in main if k not in _NOT_RECORDED]
        out = {k: main[k] for k in keys} | {f"{k}_stage": on_stage[k] for k in keys}
        distances = np.array([e.distance for e in stage_records])
        if training_delta is not None and not np.isnan(distances).any():
            out["success_delta_stage"] = float(np.mean(distances < training_delta))
        return out

    def close(self) -> None:
        """Close every env copy."""
        self.main.close()
        self.staged.close()


def evaluate(
    policy: Policy,
    env_id: str,
    episodes: int,
    seed: int,
    *,
    task: str | None = None,
    delta: float = NOMINAL_DELTA,
    success_key: str = NOMINAL_KEY,
) -> dict[str, float]:
    """Success rate and mean return of ``policy`` acting deterministically.

    :param policy: acts on a batch of observations (leading axis).
    :param env_id: a two-cube id or task name (``"T"``, ``"TwoCube-A1-v0"``) or a gymnasium id.
    :param episodes: number of episodes; episode ``i`` is reset with seed ``seed + i``.
    :param task: two-cube task to set (``set_task``) before the episodes; ``None`` keeps the env's.
    :param delta: difficulty (threshold, metres) to set with ``set_difficulty`` where the env has it.
    :param success_key: info key counted as success (``is_success`` for success at ``delta`` rather than
        at the nominal threshold); envs without it fall back to ``is_success``.
    :return: ``success`` (fraction of episodes successful at their last step), ``mean_return``,
        ``mean_length``, ``episodes``, and two diagnostics: ``final_distance`` (median over episodes of
        the last step's goal distance, metres) and ``success_5cm`` (fraction of those under 5 cm).
    """
    evaluator = Evaluator(env_id)
    try:
        return evaluator.summarise(
            evaluator.episodes(policy, episodes, seed, task=task, delta=delta, success_key=success_key)
        )
    finally:
        evaluator.close()


def episode_success(info: Mapping[str, Any], key: str = NOMINAL_KEY) -> bool:
    """``info[key]`` (``is_success_nominal`` by default) when the env reports it, else ``is_success``."""
    value = info.get(key, info.get("is_success", 0.0))
    return bool(np.asarray(value).item())


def final_distance(info: Mapping[str, Any], obs: Any) -> float:
    """The distance that decides success: ``info["distance"]`` in the two-cube envs, else the norm of
    ``achieved_goal - desired_goal`` (gymnasium-robotics' Fetch tasks); NaN for envs without goals."""
    if "distance" in info:
        return float(info["distance"])
    if isinstance(obs, Mapping) and "achieved_goal" in obs:
        return float(np.linalg.norm(np.asarray(obs["achieved_goal"]) - np.asarray(obs["desired_goal"])))
    return float("nan")


def _stack(observations: list[Any]) -> Any:
    first = observations[0]
    if isinstance(first, Mapping):
        return {key: np.stack([np.asarray(o[key]) for o in observations]) for key in first}
    return np.stack([np.asarray(o) for o in observations])


def _run_group(policy: Policy, group: list[gym.Env], seeds: list[int], success_key: str) -> list[Episode]:
    """Run one episode in each env of ``group`` in lockstep; finished envs repeat their last observation."""
    observations = [env.reset(seed=s)[0] for env, s in zip(group, seeds, strict=True)]
    records = [Episode(seed=s, first_obs=obs) for s, obs in zip(seeds, observations, strict=True)]
    while not all(e.done for e in records):
        actions = np.asarray(policy.act(_stack(observations), deterministic=True))
        if actions.ndim == 1:
            actions = actions[None]
        for i, (env, record) in enumerate(zip(group, records, strict=True)):
            if record.done:
                continue
            obs, reward, terminated, truncated, info = env.step(actions[i])
            observations[i] = obs
            record.total_return += float(reward)
            record.length += 1
            if terminated or truncated:
                record.done = True
                record.success = float(episode_success(info, success_key))
                record.distance = final_distance(info, obs)
                record.last_obs, record.last_info = obs, dict(info)
    return records
