"""TATD's curriculum (the paper's Algorithm 1 and eq. 1) and the callbacks that wire training to the runner.

Task and delta change on every sub-env at once, through ``env_method`` (SB3's recommended curriculum
pattern), and only at cycle boundaries, after the cycle's updates: no episode mixes two tasks, the first
episodes of a stage are drawn under its task, and every update runs under the task and delta its cycle's
data was collected with.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import envs
from methods.base import CheckpointFn
from methods.policy import SB3Policy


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
        self.converge_threshold = converge_threshold
        self.k = 0
        self.cycle = 0
        self.stage_start = 0
        self.converged = False

    @property
    def stage(self) -> Stage:
        return self.stages[self.k]

    @property
    def delta(self) -> float:
        rule = self.success_rule
        if rule is not None:
            return self.dn if self.rung >= rule.rungs else self.d0 + (self.dn - self.d0) * self.rung / rule.rungs
        return delta_schedule(self.cycle, self.stage.anneal_cycles, self.d0, self.dn)

    def observe(self, metrics: Mapping[str, float] | None) -> None:
        """Take the runner's evaluation of the current stage."""
        thr = self.converge_threshold
        if thr is not None and metrics and metrics.get("success_stage", 0.0) >= thr:
            self.converged = True

    def end_cycle(self, num_timesteps: int, successes: Sequence[bool] = ()) -> bool:
        """Advance one iteration, given the successes of the training episodes it finished; move to the next
        stage when this one is done. Returns True on a switch."""
        self.cycle += 1
        rule = self.success_rule
        if rule is not None and self.rung < rule.rungs:
            self.recent.extend(bool(s) for s in successes)
            if len(self.recent) >= rule.window and np.mean(self.recent[-rule.window :]) >= rule.level:
                self.rung += 1
                self.recent = []
        last = self.k == len(self.stages) - 1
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


class TrainingCallback(BaseCallback):
    """Applies the curriculum at cycle ends and hands the policy to the runner every ``eval_interval``."""

    def __init__(
        self,
        eval_interval: int,
        on_checkpoint: CheckpointFn | None,
        curriculum: Curriculum | None = None,
        task: str = "T",
    ) -> None:
        super().__init__()
        self.eval_interval = eval_interval
        self.on_checkpoint = on_checkpoint
        self.curriculum = curriculum
        self.task = task
        self.next_eval = eval_interval
        self.last_eval_step = -1
        self.history: list[dict[str, Any]] = []
        self.moved_cube2: deque[bool] = deque(maxlen=100)
        """Whether each of the last 100 finished training episodes moved cube 2 (two-cube envs only)."""
        self.stop: Any = None
        """Truthy when training should stop at the next cycle start (a :class:`methods.state.StopRequest`)."""
        self.stopped = False
        """Whether training stopped on :attr:`stop`, at a cycle boundary, before the budget ended."""
        self.on_stage_end: Callable[[str], object] | None = None
        """Called with a finished stage's task at the start of the next cycle, once the last cycle's updates
        are done (where a saved state is whole), e.g. to keep a snapshot of the state at the switch."""
        self._cycle_start = True
        self.cycle_successes: list[bool] = []
        """Successes (at the training delta) of the training episodes finished in the current cycle."""
        self._collected = False
        """Whether a cycle was collected since the last curriculum step (none yet after a (re)start)."""

    def _apply(self) -> None:
        if self.curriculum is not None:
            self.training_env.env_method("set_task", self.curriculum.stage.task)
            self.training_env.env_method("set_difficulty", self.curriculum.delta)

    def _on_training_start(self) -> None:
        self._apply()

    @property
    def stage(self) -> str:
        """The task being trained: the curriculum's current stage, else the run's task."""
        return self.curriculum.stage.task if self.curriculum else self.task

    def extras(self) -> dict[str, Any]:
        model: Any = self.model
        out: dict[str, Any] = {
            "stage": self.stage,
            "delta": self.curriculum.delta if self.curriculum else None,
        }
        if len(model.ep_success_buffer):
            out["train_success"] = float(np.mean(model.ep_success_buffer))
        if self.moved_cube2:
            out["train_moved_cube2"] = float(np.mean(self.moved_cube2))
        out.update(getattr(model, "last_train_stats", {}))
        return out

    def checkpoint(self) -> None:
        step = self.num_timesteps
        extras = self.extras()
        metrics = self.on_checkpoint(step, SB3Policy(self.model.policy), extras) if self.on_checkpoint else None
        self.history.append({"step": step, **extras, **(metrics or {})})
        if self.curriculum is not None:
            self.curriculum.observe(metrics)
        self.last_eval_step = step

    def _on_step(self) -> bool:
        if self._cycle_start and self.stop:
            # the first step of a cycle: its transitions are not stored yet, so the buffer holds whole
            # episodes and the last cycle's updates are done; the step is taken back from the count
            self.model.num_timesteps -= self.training_env.num_envs
            self.num_timesteps = self.model.num_timesteps
            self.stopped = True
            return False
        self._cycle_start = False
        dones = self.locals["dones"]
        if dones.any():  # every step passes here: look at the infos only where an episode ended
            for i in np.flatnonzero(dones):
                info = self.locals["infos"][i]
                if "moved_cube2" in info:
                    self.moved_cube2.append(info["moved_cube2"] > envs.MOVED)
                if "is_success" in info:
                    self.cycle_successes.append(bool(info["is_success"]))
        if self.num_timesteps >= self.next_eval:
            self.checkpoint()
            while self.next_eval <= self.num_timesteps:
                self.next_eval += self.eval_interval
        return True

    def _on_rollout_start(self) -> None:
        # A cycle ends here, after its gradient steps (SB3 trains between a rollout's end and the next
        # one's start), so every update runs under the task and delta its data was collected with.
        if self._collected and self.curriculum is not None:
            task = self.stage
            switched = self.curriculum.end_cycle(self.num_timesteps, self.cycle_successes)
            self.cycle_successes = []
            if switched:
                if self.on_stage_end is not None:
                    self.on_stage_end(task)
                self._apply()
                # the vec env auto-reset its envs inside the cycle's last step, under the old task: draw
                # the next episodes again, so the new stage's first episodes are the new task's
                model: Any = self.model
                model._last_obs = self.training_env.reset()
            else:
                self._apply()
        self._collected = False

    def _on_rollout_end(self) -> None:
        self._cycle_start = True
        self._collected = True

    def _on_training_end(self) -> None:
        if not self.stopped and self.last_eval_step != self.num_timesteps:
            self.checkpoint()
