"""The callbacks that wire training to the runner, one per concern, composed in one SB3 ``CallbackList``:

- :class:`StopOnRequest`: a signal's stop, taken at a cycle boundary, where a saved state is whole;
- :class:`CurriculumCallback`: TATD's task and delta (:class:`methods.curriculum.Curriculum`) at cycle ends;
- :class:`ExplorationFollowsDelta`: levers, exploration noise, target smoothing, the critics' combination and the
  action penalty following delta (``explore_delta``, ``smooth_delta``, ``twin_delta``, ``action_l2_final``);
- :class:`AirRamp`: a lever, T's air targets capped by a schedule (``air_ramp``);
- :class:`TrainingDiagnostics`: what the training episodes did (success, cube 2 moved, the last update's losses);
- :class:`Checkpoints`: the policy handed to the runner every ``eval_interval`` steps, and the history;
- :class:`SaveEvery`: the training state saved at a signal's stop and every N steps (``Method.save_every``), at a
  cycle start.

:func:`training_callbacks` builds the list every method trains with. Each callback names the attributes
that make up its part of a saved training state (``STATE``; :mod:`methods.state` saves and loads them).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, Protocol

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

import envs
from envs.two_cube import AIR_HEIGHT
from methods.base import CheckpointFn
from methods.curriculum import Curriculum
from methods.policy import SB3Policy


class ExtrasSource(Protocol):
    """A callback that adds entries to every checkpoint's extras (the runner stores them as columns)."""

    def extras(self) -> dict[str, Any]: ...


class StopOnRequest(BaseCallback):
    """Stops training at the first step of a cycle whose start found ``request`` truthy (a :class:`methods.
    state.StopRequest`; :attr:`stopping`, decided again by :class:`SaveEvery`, last, which saves the state there):
    that step's transitions are not stored yet, so the buffer holds whole episodes and the last cycle's updates
    are done. The step is taken back from the model's count. First in the list, so that the other callbacks see
    the count taken back."""

    STATE: ClassVar[tuple[str, ...]] = ()

    def __init__(self) -> None:
        super().__init__()
        self.request: Any = None
        """Truthy when training should stop at the next cycle start."""
        self.stopped = False
        """Whether training stopped on :attr:`request`, before the budget ended."""
        self.stopping = False
        """Whether the current cycle's start found :attr:`request` truthy: training stops at its first step."""

    def _on_rollout_start(self) -> None:
        self.stopping = bool(self.request)

    def _on_step(self) -> bool:
        if self.stopping:
            self.model.num_timesteps -= self.training_env.num_envs
            self.num_timesteps = self.model.num_timesteps
            self.stopped = True
            return False
        return True


class CurriculumCallback(BaseCallback):
    """Applies a :class:`~methods.curriculum.Curriculum` on every sub-env (``env_method``, SB3's curriculum
    pattern) at cycle ends, after the cycle's gradient steps, so every update runs under the task and delta
    its data was collected with; ``curriculum=None`` trains ``task`` throughout."""

    STATE: ClassVar[tuple[str, ...]] = ("final_kept",)  # the curriculum's own state is saved beside (methods.state)

    def __init__(self, curriculum: Curriculum | None, task: str) -> None:
        super().__init__()
        self.curriculum = curriculum
        self.task = task
        self.on_stage_end: Callable[[str], object] | None = None
        """Called with a finished stage's task at the start of the next cycle, once the last cycle's updates
        are done and the new stage's first episodes drawn (where a saved state is whole), e.g. to keep a
        snapshot of the state at the switch."""
        self.on_final_delta: Callable[[str], object] | None = None
        """Called with the last stage's task at the start of a cycle where its delta has just come down to the
        curriculum's last value (``Curriculum.at_final_delta``; once a run, at its first descent: not again after a
        step back up, not at a (re)start that finds it there, nor on a stage that starts there: a fixed delta, or
        no anneal), at the same whole-state point as ``on_stage_end``: e.g. to keep a state to start lever arms at
        that delta from."""
        self._final = False
        """Whether the curriculum stood at its final delta at the last cycle start."""
        self.final_kept = False
        """Whether ``on_final_delta`` was called in this run (saved: once a run, its first descent only)."""
        self.cycle_successes: list[bool] = []
        """Successes (at the training delta) of the training episodes finished in the current cycle."""
        self._collected = False
        """Whether a cycle was collected since the last curriculum step (none yet after a (re)start)."""

    @property
    def stage(self) -> str:
        """The task being trained: the curriculum's current stage, else the run's task."""
        return self.curriculum.stage.task if self.curriculum else self.task

    def _apply(self) -> None:
        if self.curriculum is not None:
            self.training_env.env_method("set_task", self.curriculum.stage.task)
            self.training_env.env_method("set_difficulty", self.curriculum.delta)

    def _on_training_start(self) -> None:
        self._apply()
        self._final = self.curriculum is not None and self.curriculum.at_final_delta

    def _on_step(self) -> bool:
        if self.curriculum is not None and self.locals["dones"].any():
            for i in np.flatnonzero(self.locals["dones"]):
                info = self.locals["infos"][i]
                if "is_success" in info:
                    self.cycle_successes.append(bool(info["is_success"]))
        return True

    def _on_rollout_start(self) -> None:
        # A cycle ends here, after its gradient steps (SB3 trains between a rollout's end and the next one's start).
        if self._collected and self.curriculum is not None:
            task = self.stage
            switched = self.curriculum.end_cycle(self.num_timesteps, self.cycle_successes)
            self.cycle_successes = []
            self._apply()
            if switched:
                # the vec env auto-reset its envs inside the cycle's last step, under the old task: draw
                # the next episodes again, so the new stage's first episodes are the new task's
                model: Any = self.model
                model._last_obs = self.training_env.reset()
                if hasattr(model, "episodes_restarted"):  # e.g. the core's per-episode hold_air draws
                    model.episodes_restarted()
                if self.on_stage_end is not None:  # after the new stage's first draw: a run resumed from here
                    self.on_stage_end(task)  # draws the same episodes again
            final, self._final = self._final, self.curriculum.at_final_delta
            came_down = self._final and not final and not switched  # within the stage: not a stage that starts there
            if came_down and not self.final_kept and self.on_final_delta is not None:
                self.final_kept = True  # before the call, so a state it saves says so
                self.on_final_delta(self.stage)
        self._collected = False

    def _on_rollout_end(self) -> None:
        self._collected = True

    def extras(self) -> dict[str, Any]:
        return {"stage": self.stage, "delta": self.curriculum.delta if self.curriculum else None}

    def observe(self, metrics: Mapping[str, float] | None) -> None:
        """Hand the runner's evaluation to the curriculum (a stage may end early on it)."""
        if self.curriculum is not None:
            self.curriculum.observe(metrics)


class ExplorationFollowsDelta(BaseCallback):
    """Levers (``explore_delta``, ``smooth_delta``, not the paper's): at each cycle start, after the
    curriculum's step, the Gaussian noise's std and the random-action probability (``explore_delta``) and
    the critic target's smoothing noise (``smooth_delta``) are their configured values times delta / D_k0,
    the current threshold's share of the stage's first one; a value given as None is left alone. The noise
    object SB3 acts with is changed in place (its ``learn`` hands it to every cycle's rollout, wrapped per
    sub-env once at the start), so the cycle about to be collected uses the new std, and the cycle's
    updates the new smoothing. With ``twin`` (``twin_delta``) the cycle's targets on T take the target
    critics' minimum once delta is below D_k0, and their mean while it is D_k0 and on the other stages. With
    ``action_l2`` (``action_l2_final``: the usual penalty, the final one) the actor's action penalty is the final
    one while the curriculum's last stage stands at its last delta. Its extras are the values in use
    (``twin_min``: 1 for the minimum; the penalty has no column: ``stage`` and ``delta`` say which is in use)."""

    STATE: ClassVar[tuple[str, ...]] = ()  # a function of the curriculum's delta, which is saved

    def __init__(
        self,
        curriculum: Curriculum,
        noise_eps: float | None,
        random_eps: float | None,
        target_noise: float | None = None,
        twin: bool = False,
        action_l2: tuple[float, float] | None = None,
    ) -> None:
        super().__init__()
        self.curriculum = curriculum
        self.noise_eps = noise_eps
        self.random_eps = random_eps
        self.target_noise = target_noise
        self.twin = twin
        self.action_l2 = action_l2

    def _noises(self) -> list[Any]:
        noise: Any = self.model.action_noise
        return list(getattr(noise, "noises", [noise]))  # SB3's VectorizedActionNoise holds one per sub-env

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        scale = self.curriculum.delta / self.curriculum.d0
        model: Any = self.model
        if self.noise_eps is not None:
            for noise in self._noises():
                noise._sigma = self.noise_eps * scale * np.ones_like(noise._sigma)
        if self.random_eps is not None:
            model.random_eps = self.random_eps * scale
        if self.target_noise is not None:
            model.target_policy_noise = self.target_noise * scale
        if self.twin:
            tight = self.curriculum.stage.task == "T" and scale < 1.0 - 1e-9
            model.twin_target = "min" if tight else "mean"
        if self.action_l2 is not None:
            usual, final = self.action_l2
            model.action_l2 = final if self.curriculum.at_final_delta else usual

    def extras(self) -> dict[str, Any]:
        model: Any = self.model
        out: dict[str, Any] = {}
        if self.noise_eps is not None:
            out["noise_eps"] = float(self._noises()[0]._sigma[0])
        if self.random_eps is not None:
            out["random_eps"] = float(model.random_eps)
        if self.target_noise is not None:
            out["target_noise"] = float(model.target_policy_noise)
        if self.twin:
            out["twin_min"] = float(model.twin_target == "min")
        return out


class AirRamp(BaseCallback):
    """A lever (``air_ramp``, not the paper's): at each cycle start of T, the training envs draw cube 2's air
    targets at most a cap above the table (``TwoCubeEnv.set_air_cap``) that rises linearly from ``start``
    to T's highest over the first ``steps`` steps of T (counted from T's start under a curriculum, from the
    run's start without one), then stays there. The vec env draws each cycle's episodes at the previous
    cycle's last step, so a cap applies from the next cycle on. Its extra is the cap in use (none before T)."""

    STATE: ClassVar[tuple[str, ...]] = ()  # a function of the step and the curriculum's stage start, both saved

    def __init__(self, steps: int, start: float, curriculum: Curriculum | None, task: str) -> None:
        super().__init__()
        self.steps, self.start = steps, start
        self.curriculum, self.task = curriculum, task
        self.cap = float("nan")

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        self.apply(self.model)

    def apply(self, model: Any) -> None:
        """Set the cap for ``model``'s step on its training envs: also before T (the start's, so that T's first
        episodes, drawn at the switch, are capped; earlier tasks take the same random numbers whatever the
        cap), and by ``train`` before SB3's first reset of a run (a resume's replays the episodes under way
        with the cap they were drawn with, :class:`methods.state.ReplayableReset`)."""
        cur = self.curriculum
        task = cur.stage.task if cur is not None else self.task
        into = model.num_timesteps - (cur.stage_start if cur is not None else 0)
        ramped = self.start + (AIR_HEIGHT[1] - self.start) * min(1.0, into / self.steps)
        self.cap = ramped if task == "T" else float("nan")
        model.env.env_method("set_air_cap", ramped if task == "T" else self.start)

    def extras(self) -> dict[str, Any]:
        return {} if np.isnan(self.cap) else {"air_cap": self.cap}  # before T: no cap in use


class TrainingDiagnostics(BaseCallback):
    """What the training episodes did, for the checkpoint rows: success at the training delta (SB3's
    ``ep_success_buffer``), the share of the last 100 that moved cube 2 (envs whose infos report it), and
    the last update's losses (``model.last_train_stats``, where the algorithm keeps them)."""

    STATE: ClassVar[tuple[str, ...]] = ("moved_cube2",)

    def __init__(self) -> None:
        super().__init__()
        self.moved_cube2: deque[bool] = deque(maxlen=100)
        """Whether each of the last 100 finished training episodes moved cube 2 (two-cube envs only)."""

    def _on_step(self) -> bool:
        dones = self.locals["dones"]
        if dones.any():  # every step passes here: look at the infos only where an episode ended
            for i in np.flatnonzero(dones):
                info = self.locals["infos"][i]
                if "moved_cube2" in info:
                    self.moved_cube2.append(info["moved_cube2"] > envs.MOVED)
        return True

    def extras(self) -> dict[str, Any]:
        model: Any = self.model
        out: dict[str, Any] = {}
        if len(model.ep_success_buffer):
            out["train_success"] = float(np.mean(model.ep_success_buffer))
        if self.moved_cube2:
            out["train_moved_cube2"] = float(np.mean(self.moved_cube2))
        out.update(getattr(model, "last_train_stats", {}))
        return out


class Checkpoints(BaseCallback):
    """Hands the policy to the runner (``on_checkpoint``) every ``eval_interval`` steps and once at the end
    (unless training was stopped: the run's last step is scored there, after its last updates), with the
    ``sources``' extras; the runner's metrics go to ``observers``
    and, with the extras, into :attr:`history`."""

    STATE: ClassVar[tuple[str, ...]] = ("next_eval", "last_eval_step", "history")

    def __init__(
        self,
        eval_interval: int,
        on_checkpoint: CheckpointFn | None,
        sources: Sequence[ExtrasSource] = (),
        observers: Sequence[Callable[[Mapping[str, float] | None], object]] = (),
        stop: StopOnRequest | None = None,
    ) -> None:
        super().__init__()
        self.eval_interval = eval_interval
        self.on_checkpoint = on_checkpoint
        self.sources = list(sources)
        self.observers = list(observers)
        self.stop = stop
        self.next_eval = eval_interval
        self.last_eval_step = -1
        self.history: list[dict[str, Any]] = []

    def checkpoint(self) -> None:
        step = self.num_timesteps
        extras: dict[str, Any] = {}
        for source in self.sources:
            extras.update(source.extras())
        metrics = self.on_checkpoint(step, SB3Policy(self.model.policy), extras) if self.on_checkpoint else None
        self.history.append({"step": step, **extras, **(metrics or {})})
        for observe in self.observers:
            observe(metrics)
        self.last_eval_step = step

    def _on_step(self) -> bool:
        # The run's last step is scored at its end instead, after the updates that follow the last collection
        # (SB3 trains after each collection), so that the last row scores the policy the run stores.
        if self.num_timesteps >= self.next_eval and self.num_timesteps < self.model._total_timesteps:
            self.checkpoint()
            while self.next_eval <= self.num_timesteps:
                self.next_eval += self.eval_interval
        return True

    def _on_training_end(self) -> None:
        stopped = self.stop is not None and self.stop.stopped
        if not stopped and self.last_eval_step != self.num_timesteps:
            self.checkpoint()


class SaveEvery(BaseCallback):
    """Calls ``save`` at the cycle start where ``stop`` is stopping, and (with ``every``) at the first cycle
    start at or past each multiple of ``every`` steps: after the last cycle's updates and every other callback's
    cycle start, before the next cycle's first step, where a saved state is whole and a resumed run goes on as
    the run itself would. Last in the list. Its schedule follows the step count, so a resumed run keeps it
    without a saved part."""

    STATE: ClassVar[tuple[str, ...]] = ()

    def __init__(self, every: int | None, save: Callable[[], Any], stop: StopOnRequest | None = None) -> None:
        super().__init__()
        if every is not None and every <= 0:
            raise ValueError(f"save_every must be a positive number of steps, got {every!r}")
        self.every, self.save, self.stop = every, save, stop
        self._next: int | None = None

    def _on_rollout_start(self) -> None:
        step = self.model.num_timesteps
        if self.stop is not None:  # a signal during the other callbacks' cycle start stops this cycle too
            self.stop.stopping = bool(self.stop.request)
        due = self.every is not None and self._next is not None and step >= self._next
        if due or (self.stop is not None and self.stop.stopping):
            self.save()
        if self.every is not None and (self._next is None or due):  # the first cycle (or the first after a
            self._next = (step // self.every + 1) * self.every  # resume), or a save: the next multiple from here

    def _on_step(self) -> bool:
        return True


class TrainingCallbacks(CallbackList):
    """The callbacks a method trains with, in their order (stop, curriculum, exploration, diagnostics,
    checkpoints), with the members named; :meth:`state` and :meth:`load_state` are their parts of a saved
    training state. ``exploration`` (the ``explore_delta`` lever) follows the curriculum's step, and so do
    ``levers``, further callbacks whose extras go into the checkpoints (``AirRamp``)."""

    def __init__(
        self,
        eval_interval: int,
        on_checkpoint: CheckpointFn | None,
        curriculum: Curriculum | None = None,
        task: str = "T",
        before: Sequence[BaseCallback] = (),
        exploration: ExplorationFollowsDelta | None = None,
        levers: Sequence[BaseCallback] = (),
    ) -> None:
        self.stop = StopOnRequest()
        self.schedule = CurriculumCallback(curriculum, task)
        self.diagnostics = TrainingDiagnostics()
        after: list[Any] = [*([exploration] if exploration is not None else []), *levers]  # each an ExtrasSource
        self.checkpoints = Checkpoints(
            eval_interval,
            on_checkpoint,
            sources=(self.schedule, *after, self.diagnostics),
            observers=(self.schedule.observe,),
            stop=self.stop,
        )
        super().__init__([self.stop, *before, self.schedule, *after, self.diagnostics, self.checkpoints])

    def _on_step(self) -> bool:
        # SB3's CallbackList calls every member on every step; a stop ends the step before the others see it
        return self.stop.on_step() and all([cb.on_step() for cb in self.callbacks[1:]])

    @property
    def curriculum(self) -> Curriculum | None:
        return self.schedule.curriculum

    @property
    def stage(self) -> str:
        return self.schedule.stage

    @property
    def history(self) -> list[dict[str, Any]]:
        return self.checkpoints.history

    @property
    def stopped(self) -> bool:
        return self.stop.stopped

    def members(self) -> dict[str, StopOnRequest | CurriculumCallback | TrainingDiagnostics | Checkpoints]:
        """The callbacks, by the name their part of a saved state goes under (the exploration callback
        has none: its values follow the curriculum's saved delta)."""
        return {
            "stop": self.stop,
            "schedule": self.schedule,
            "diagnostics": self.diagnostics,
            "checkpoints": self.checkpoints,
        }

    def state(self) -> dict[str, dict[str, Any]]:
        return {name: {k: getattr(cb, k) for k in cb.STATE} for name, cb in self.members().items() if cb.STATE}

    def load_state(self, saved: Mapping[str, Mapping[str, Any]]) -> None:
        members = self.members()
        for name, values in saved.items():
            for key, value in values.items():
                setattr(members[name], key, value)
