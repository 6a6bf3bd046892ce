"""HER with a bigger batch: a method of your own, run beside the suite's (README, "Your own method").

``tatd run PROTOCOL --methods-module methods.examples.her_big_batch``, or ``methods_module = "..."`` at the
top of the protocol, adds ``METHODS`` to the registry; a ``[methods.her_big_batch]`` table then runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from methods import Budget, HerConfig
from methods.her_family import HerFamilyMethod


@dataclass(frozen=True)
class BigBatchConfig(HerConfig):
    """HER's settings, and how much bigger its batch is."""

    batch_scale: int = 4
    """Each gradient step samples ``batch_scale`` times HER's batch (``batch_per_env * n_envs``)."""


class HerBigBatch(HerFamilyMethod):
    """HER as published with ``batch_scale`` times the batch: the same updates, less noisy gradients."""

    name = "her_big_batch"
    description = "HER with a 4x batch (1024 per env), an example method from outside the registry"
    Config = BigBatchConfig
    config: BigBatchConfig

    def __init__(self, config: BigBatchConfig | None = None) -> None:
        super().__init__(config)  # HER's settings are checked by HER's code
        if self.config.batch_scale < 1:
            raise ValueError(f"batch_scale must be >= 1, got {self.config.batch_scale}")

    def build(self, task: str, budget: Budget, seed: int, workdir: Path | None) -> tuple[Any, Any]:
        model, curriculum = super().build(task, budget, seed, workdir)
        model.batch_size *= self.config.batch_scale
        return model, curriculum


METHODS = [HerBigBatch]
