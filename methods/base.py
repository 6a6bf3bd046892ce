"""The one method interface every method of the suite implements.

Data flow: the runner calls ``Method.train(task, budget, seed, on_checkpoint=..., workdir=...)``; the method
trains and calls ``on_checkpoint(step, policy, extras)`` at every evaluation interval, so that the runner,
not the method, evaluates (same routine, same episodes, nominal delta for every method). ``train`` returns
the final :class:`Policy`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

Obs = Mapping[str, np.ndarray]


class Policy(abc.ABC):
    """A trained policy: acts on one observation (or a batch with a leading axis), saves, loads, exports."""

    @abc.abstractmethod
    def act(self, obs: Obs, deterministic: bool = True) -> np.ndarray:
        """Action(s) in [-1, 1]^4 for a Dict observation; batched when obs arrays carry a leading axis."""

    @abc.abstractmethod
    def save(self, path: str | Path) -> Path:
        """Save to ``path`` (a file); returns the path written."""

    @classmethod
    @abc.abstractmethod
    def load(cls, path: str | Path) -> Policy:
        """Load a policy saved by :meth:`save`."""

    @abc.abstractmethod
    def export_torchscript(self, path: str | Path) -> Path:
        """Write the deterministic actor with its observation normaliser as TorchScript.

        The scripted module maps ``(observation, desired_goal)`` float32 tensors of shape ``(N, d)`` to
        actions ``(N, 4)``, so a trained policy can drive an arm outside Python.
        """


@dataclass(frozen=True)
class Budget:
    """How long a method trains, in environment steps."""

    total_steps: int
    """Environment steps in all (summed over vectorised sub-envs)."""
    eval_interval: int
    """Environment steps between two calls of ``on_checkpoint``."""
    stage_steps: Mapping[str, int] = field(default_factory=dict)
    """Per-stage step budgets for curriculum methods (e.g. ``{"A1": ..., "A2": ..., "T": ...}``);
    empty means ``total_steps`` is split by the method's own default shares."""

    def __post_init__(self) -> None:
        if self.total_steps <= 0:
            raise ValueError(f"budget total_steps must be positive, got {self.total_steps}")
        if self.eval_interval <= 0:
            raise ValueError(f"budget eval_interval must be positive, got {self.eval_interval}")
        for stage, steps in self.stage_steps.items():
            if steps <= 0:
                raise ValueError(f"budget for stage {stage!r} must be positive, got {steps}")


RETIRED_THREADS: Mapping[str, tuple[Any, str]] = MappingProxyType(
    {"torch_threads": (1, "a run's torch threads are its caller's: tatd run --threads, tatd train --threads")}
)
"""The ``RETIRED`` entry of the configs that had ``torch_threads`` (= 1 in every committed trial): the method
set torch's threads from it and so undid the runner's ``--threads``; the caller owns the count now."""


CheckpointFn = Callable[[int, Policy, Mapping[str, Any]], "Mapping[str, float] | None"]
"""``on_checkpoint(step, policy, extras) -> metrics``. ``extras`` carry ``stage`` (the task being trained)
and ``delta`` (its current threshold). The runner evaluates and returns its metrics, e.g.
``{"success": 0.1, "success_stage": 0.93}`` (success at the nominal delta on the evaluation task and on the
current stage); a curriculum method ends a stage early when ``success_stage`` reaches its threshold."""


class TrainingInterrupted(Exception):
    """Training stopped on SIGTERM or SIGINT before its budget ended, with its state saved to resume from."""

    def __init__(self, step: int, state: Path) -> None:
        super().__init__(f"training stopped at step {step}; its state is saved in {state}")
        self.step = step
        """Environment steps done when it stopped."""
        self.state = state
        """Folder of the saved state (inside the ``workdir`` given to ``train``)."""


def without_temp_logs(model: Any) -> Any:
    """``model`` (an SB3 algorithm) with a logger that writes nothing, where it has no TensorBoard folder and
    prints nothing (``verbose`` 0): SB3's ``learn`` otherwise makes an empty ``SB3-<time>`` folder in the
    system's temp folder at every call (one per trial, one per cycle in ``tatd bench``)."""
    from stable_baselines3.common.logger import Logger

    if model.tensorboard_log is None and not model.verbose:
        model.set_logger(Logger(folder=None, output_formats=[]))
    return model


class Method(abc.ABC):
    """A trainable method. Subclasses set ``name``, ``description`` and ``Config`` (a frozen dataclass)."""

    name: ClassVar[str]
    description: ClassVar[str]
    Config: ClassVar[type]

    resumable: ClassVar[bool] = False
    """Whether :meth:`train` resumes from a state saved in its ``workdir`` (and saves one when stopped by
    SIGTERM or SIGINT, raising :class:`TrainingInterrupted`); other methods restart from scratch."""

    tensorboard_log: str | None = None
    """Folder for SB3's TensorBoard logs (needs the ``tensorboard`` package); ``None``: no logs."""

    save_every: int = 0
    """A :attr:`resumable` method with a ``workdir`` also saves its training state at the first cycle start
    after every this many steps (0: only when stopped), so a kill without a signal loses at most that much,
    and probes can read a run in flight. Saving draws no random numbers: the run is the same either way."""

    def __init__(self, config: Any | None = None) -> None:
        self.config = config if config is not None else self.Config(**getattr(self, "defaults", {}))

    def cycle_steps(self, task: str) -> int:
        """Environment steps of one training cycle on ``task`` (a rollout and its updates). Training stops
        only between cycles, so a budget trains up to the next multiple of this; 1: exactly the budget."""
        return 1

    @abc.abstractmethod
    def train(
        self,
        task: str,
        budget: Budget,
        seed: int,
        *,
        on_checkpoint: CheckpointFn | None = None,
        workdir: str | Path | None = None,
    ) -> Policy:
        """Train on ``task`` (an env id or a two-cube task name) within ``budget``; return the policy.

        :param workdir: a folder the method may keep files in; a :attr:`resumable` method keeps its
            training state there when stopped, and resumes from it.
        """
