"""Cost model of a protocol, printed before a run starts: CPU-hours from stated throughput assumptions."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import envs
from protocols.trials import Trial

EVAL_STEPS_PER_SECOND = 1000.0
"""Assumed environment steps per second of evaluation (deterministic actor, no updates) on one core."""

LOCAL_LIMIT_HOURS = 2.0
"""Estimated wall-clock hours beyond which ``tatd run`` on the local backend starts nothing without
``--yes`` (the ``paper`` protocol is ~86 h on 2 cores: a cluster's work)."""


@dataclass(frozen=True)
class Cost:
    """Estimated cost of running some trials."""

    trials: int
    """Number of trials."""
    train_steps: int
    """Environment steps of training, all trials together."""
    eval_steps: int
    """Environment steps of evaluation, all trials together: each checkpoint's episodes at the evaluation
    task's length H, again on the stage while a curriculum trains another (:func:`eval_steps`)."""
    cpu_hours: float
    """Estimated CPU-hours (one core per trial)."""
    steps_per_second: float
    """The training-throughput assumption used."""
    basis: str = ""
    """Where that assumption was measured, for the line (see :func:`throughput`)."""
    begun: int = 0
    """How many of the trials go on from a state (a resume, or ``--reuse``): only their steps left are counted."""
    begun_left: int = 0
    """Training steps left of those trials, together."""
    begun_total: int = 0
    """Their budgets' training steps, together."""
    longest_hours: float = 0.0
    """The hours of the longest trial: no number of cores finishes sooner."""

    def wall_hours(self, cores: int) -> float:
        """Wall-clock hours on ``cores`` cores running one single-threaded trial each."""
        return max(self.cpu_hours / max(1, min(cores, self.trials)), self.longest_hours) if self.trials else 0.0

    def line(self, cores: int) -> str:
        """One line for people."""
        return (
            f"estimated cost: {self.trials} trials, {self.cpu_hours:.2f} CPU-hours "
            f"(about {self.wall_hours(cores):.2f} h on {cores} cores), assuming {self.steps_per_second:g} "
            f"training env steps/s per trial on one core{self.basis} and {EVAL_STEPS_PER_SECOND:g} evaluation steps/s "
            f"at each evaluation task's episode length "
            f"(measure: `tatd bench train`, or time `tatd run PROTOCOL --methods M`)"
            + (
                f"; {self.begun} of them go on from a saved state, with {self.begun_left:,} of their "
                f"{self.begun_total:,} training steps left"
                if self.begun
                else ""
            )
        )


def throughput(native: float, fp32: float | None, native_bf16: bool | None) -> tuple[float, str]:
    """The training rate to assume, and where it was measured: the protocol's ``native`` rate
    (``cost.steps_per_second``, a CPU with native bf16) or its ``fp32`` one (``cost.steps_per_second_fp32``,
    a CPU without, where a bf16 core's update runs in fp32), by ``native_bf16`` (this CPU's,
    ``methods.core.native_bf16()``; ``None``: the trials run on other machines, a Ray cluster's).
    Without an fp32 rate a CPU without native bf16 gets the native one, with a warning that it is optimistic."""
    if native_bf16 is None:
        return native, " (measured with native bf16; a cluster CPU without it trains several times slower)"
    if native_bf16:
        return native, " (measured with native bf16, as this CPU has)"
    if fp32 is not None:
        return fp32, " (measured without native bf16, as on this CPU)"
    return native, " (measured with native bf16, which this CPU lacks: expect several times slower)"


def eval_steps(trial: Trial, begun: int = 0) -> int:
    """Evaluation env steps of ``trial`` from step ``begun`` to its end: each checkpoint runs its episodes for
    the evaluation task's H (50 on Fetch's tasks, 150 on the two-cube ones; episodes never end early), and
    again on the stage while a curriculum trains a stage other than the evaluation task. Stages are placed at
    their budgets (:func:`methods.curriculum.stage_budgets`, the last one to the end): one that ends early
    leaves fewer."""
    from methods.curriculum import run_stages, stage_budgets  # here: the report imports this module, never torch

    steps = max(0, trial.total_steps - begun)
    configured = trial.config.get("stages")
    other = 0
    if configured:  # a curriculum method: its run's stages, as it cuts them at the task
        stages = run_stages(configured, trial.task)
        budgets = stage_budgets(stages, trial.total_steps, trial.stage_steps, trial.config.get("stage_shares") or ())
        start = 0
        for i, (stage, length) in enumerate(zip(stages, budgets, strict=True)):
            end = trial.total_steps if i == len(stages) - 1 else start + length
            if stage != trial.eval_task:
                other += max(0, min(end, trial.total_steps) - max(start, begun))
            start = end
    per_checkpoint = trial.eval_episodes * envs.episode_steps(trial.eval_task)
    return (math.ceil(steps / trial.eval_interval) + math.ceil(other / trial.eval_interval)) * per_checkpoint


def estimate(
    trials: list[Trial], steps_per_second: float, basis: str = "", begun: Mapping[str, int] | None = None
) -> Cost:
    """Cost of ``trials`` when training runs at ``steps_per_second`` per trial per core (measured as ``basis``
    says), counting for each trial id in ``begun`` only the steps after the step it goes on from."""
    begun = begun or {}
    left = {t.id: max(0, t.total_steps - begun.get(t.id, 0)) for t in trials}
    evals = {t.id: eval_steps(t, begun.get(t.id, 0)) for t in trials}
    hours = {t.id: (left[t.id] / steps_per_second + evals[t.id] / EVAL_STEPS_PER_SECOND) / 3600.0 for t in trials}
    started = [t for t in trials if begun.get(t.id, 0) > 0]
    return Cost(
        len(trials),
        sum(left.values()),
        sum(evals.values()),
        sum(hours.values()),
        steps_per_second,
        basis,
        len(started),
        sum(left[t.id] for t in started),
        sum(t.total_steps for t in started),
        max(hours.values(), default=0.0),
    )
