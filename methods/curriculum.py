"""TATD's curriculum (the paper's Algorithm 1 and eq. 1): the stages, and delta's schedule inside each.

``methods.callbacks.CurriculumCallback`` applies it: task and delta change on every sub-env at once, and
only at cycle boundaries, after the cycle's updates: no episode mixes two tasks, the first episodes of a
stage are drawn under its task, and every update runs under the task and delta its cycle's data was
collected with.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

import envs
from methods.settings import CurriculumSettings


def run_stages(configured: Sequence[str], task: str) -> tuple[str, ...]:
    """The stages a run on ``task`` trains (the method's contract: it trains for the task it is given): the
    ``configured`` stages up to and including ``task``; a two-cube task they do not hold is trained alone (HER on
    A1 trains A1), and so is any other env id."""
    name = envs.task_of(task)
    if name is None:
        return (task,)
    configured = tuple(configured)
    return configured[: configured.index(name) + 1] if name in configured else (name,)


def stage_budgets(
    stages: Sequence[str], total_steps: int, stage_steps: Mapping[str, int], shares: Sequence[float] = ()
) -> list[int]:
    """Each stage's step budget: ``stage_steps`` where given, else ``total_steps`` split by ``shares`` (equal
    shares when empty).

    :raises ValueError: when ``stage_steps`` is given and lacks a stage.
    """
    if stage_steps:
        missing = [s for s in stages if s not in stage_steps]
        if missing:
            raise ValueError(f"budget has no steps for stage(s) {missing}")
        return [stage_steps[s] for s in stages]
    weights = np.asarray(shares or [1.0] * len(stages), dtype=float)
    return [int(total_steps * w / weights.sum()) for w in weights]


def delta_schedule(i: int, anneal_iters: int, d0: float, dn: float) -> float:
    """Eq. (1): ``D_ki = (D_kn - D_k0) / I_k * i + D_k0`` for ``i <= I_k``, else ``D_kn``."""
    if anneal_iters <= 0 or i >= anneal_iters:
        return dn
    return (dn - d0) / anneal_iters * i + d0


@dataclass(frozen=True)
class SuccessRule:
    """A lever (not the paper's eq. 1): delta shrinks by one of ``rungs`` equal steps from D_k0 to D_kn
    whenever the training success at the current delta, over at least the last ``window`` finished
    training episodes since the previous step, reaches ``level``; each stage starts again at D_k0."""

    level: float = 0.3
    """Training success (at the current delta) that moves delta one rung down."""
    rungs: int = 20
    """Equal steps from D_k0 to D_kn."""
    window: int = 64
    """Finished training episodes since the last step that the success is measured over."""
    signal: str = "training"
    """What is measured: ``"training"``, the training episodes' success (exploration noise included); or
    ``"evaluation"``, the runner's greedy success on the stage at the current delta at each checkpoint
    (``success_delta_stage``), one rung per checkpoint that reaches ``level`` (``window`` unused)."""
    back_level: float | None = None
    """``"evaluation"`` only: a checkpoint whose greedy success on the stage at 5 cm (``success_5cm_stage``)
    falls below this moves delta one rung back up instead (None: never back). A policy that comes apart at
    a tight delta gets the coarser reward it last held at."""
    hold_level: float | None = None
    """``"evaluation"`` only: on the last stage, the success at the first rung (D_k0) that moves delta off it,
    in place of ``level`` (None: ``level``)."""
    hold_cycles: int = 0
    """With ``hold_level``: it applies in the last stage's first this many cycles only (0: throughout)."""


@dataclass(frozen=True)
class Stage:
    """One stage of the curriculum: a task trained for at most ``steps`` env steps."""

    task: str
    steps: int
    anneal_cycles: int


class Curriculum:
    """Stages ``A_1 .. A_N, T`` with delta annealed inside each (eq. 1); a stage ends at its budget, or
    when the runner's evaluation of the stage at the nominal delta reaches ``converge_threshold``.
    The last stage never ends early."""

    def __init__(
        self,
        stages: Sequence[Stage],
        d0: float,
        dn: float,
        converge_threshold: float | None,
        success_rule: SuccessRule | None = None,
        final_train: float | None = None,
    ) -> None:
        if not stages:
            raise ValueError("a curriculum needs at least one stage")
        self.success_rule = success_rule
        self.rung = 0
        """Steps of delta taken in this stage (``success_rule`` only)."""
        self.recent: list[bool] = []
        """Training episodes' successes since the last step of delta (``success_rule`` only)."""
        self.stages = list(stages)
        self.d0, self.dn = d0, dn
        self.final_train = final_train
        """The last stage's delta once it is down to ``dn`` (None: ``dn``; ``delta_final_train``)."""
        self.converge_threshold = converge_threshold
        self.k = 0
        self.cycle = 0
        self.stage_start = 0
        self.converged = False

    @classmethod
    def from_settings(
        cls, settings: CurriculumSettings, stage_steps: Mapping[str, int], cycle_steps: int
    ) -> Curriculum:
        """The curriculum of ``settings`` over the stages of ``stage_steps`` (task -> its env steps, in order),
        delta annealed over ``anneal_fraction`` of each stage's cycles of ``cycle_steps``."""
        rule = None
        if settings.delta_rule in ("success", "evaluated"):
            signal = "training" if settings.delta_rule == "success" else "evaluation"
            rule = SuccessRule(
                settings.delta_level,
                settings.delta_rungs,
                settings.delta_window,
                signal,
                settings.delta_back_level,
                settings.delta_hold_level,
                -(-settings.delta_hold_steps // cycle_steps),  # whole cycles, rounded up
            )
        return cls(
            [Stage(t, s, int(settings.anneal_fraction * s / cycle_steps)) for t, s in stage_steps.items()],
            settings.delta_start,
            settings.delta_end,
            settings.converge_threshold,
            rule,
            settings.delta_final_train,
        )

    @property
    def stage(self) -> Stage:
        return self.stages[self.k]

    @property
    def on_last_stage(self) -> bool:
        """Whether the curriculum is in its last stage (the task trained to the budget's end)."""
        return self.k == len(self.stages) - 1

    def _scheduled(self) -> float:
        """Delta as the schedule (eq. 1 or the success rule) has it, before ``final_train``."""
        rule = self.success_rule
        if rule is not None:
            return self.dn if self.rung >= rule.rungs else self.d0 + (self.dn - self.d0) * self.rung / rule.rungs
        return delta_schedule(self.cycle, self.stage.anneal_cycles, self.d0, self.dn)

    @property
    def at_final_delta(self) -> bool:
        """Whether the curriculum is on its last stage with delta's schedule down to ``dn`` (its last rung, or the
        end of eq. (1)'s anneal): where ``final_train`` and the ``action_l2_final`` lever act."""
        return self.on_last_stage and self._scheduled() <= self.dn * (1.0 + 1e-9)

    @property
    def delta(self) -> float:
        if self.final_train is not None and self.at_final_delta:
            return self.final_train
        return self._scheduled()

    def observe(self, metrics: Mapping[str, float] | None) -> None:
        """Take the runner's evaluation of the current stage: it may end the stage early, and under an
        ``"evaluation"`` success rule, its success at the current delta moves delta one rung down (or, with
        ``back_level``, its success at 5 cm below that level one rung back up; with ``hold_level``, the last
        stage's first rung needs that level instead, in its first ``hold_cycles`` cycles where given)."""
        thr = self.converge_threshold
        if thr is not None and metrics and metrics.get("success_stage", 0.0) >= thr:
            self.converged = True
        rule = self.success_rule
        if rule is None or rule.signal != "evaluation" or not metrics:
            return
        coarse = metrics.get("success_5cm_stage")
        if rule.back_level is not None and coarse is not None and coarse < rule.back_level:
            self.rung = max(self.rung - 1, 0)
        elif self.rung < rule.rungs and metrics.get("success_delta_stage", 0.0) >= self._level(rule):
            self.rung += 1

    def _level(self, rule: SuccessRule) -> float:
        """The evaluated success that moves delta one rung down from where it is now."""
        holding = not rule.hold_cycles or self.cycle < rule.hold_cycles
        if rule.hold_level is not None and self.rung == 0 and self.on_last_stage and holding:
            return rule.hold_level
        return rule.level

    def end_cycle(self, num_timesteps: int, successes: Sequence[bool] = ()) -> bool:
        """Advance one iteration, given the successes of the training episodes it finished; move to the next
        stage when this one is done. Returns True on a switch."""
        self.cycle += 1
        rule = self.success_rule
        if rule is not None and rule.signal == "training" and self.rung < rule.rungs:
            self.recent.extend(bool(s) for s in successes)
            if len(self.recent) >= rule.window and np.mean(self.recent[-rule.window :]) >= rule.level:
                self.rung += 1
                self.recent = []
        last = self.on_last_stage
        over = num_timesteps - self.stage_start >= self.stage.steps
        if not last and (over or self.converged):
            self.k += 1
            self.cycle = 0
            self.rung = 0
            self.recent = []
            self.stage_start = num_timesteps
            self.converged = False
            return True
        return False
