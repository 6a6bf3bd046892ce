"""HER with a bigger batch: a method of your own, run beside the suite's (README, "Your own method").

``tatd run PROTOCOL --methods-module methods.examples.her_big_batch``, or ``methods_module = "..."`` at the
top of the protocol, adds ``METHODS`` to the registry; a ``[methods.her_big_batch]`` table then runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from methods import Budget, HerConfig, checks
from methods.her_family import HerFamilyMethod


@dataclass(frozen=True)
class BigBatchConfig(HerConfig):
    """HER's settings, and how much bigger its batch is."""

    batch_scale: int = 4
    """Each gradient step samples ``batch_scale`` times HER's batch (``batch_per_env * n_envs``)."""

    def check(self) -> None:  # run when the config is made, so a bad value stops a protocol before it runs
        super().check()  # HER's settings are checked by HER's code
        checks.integers(self, 1, "batch_scale")


class HerBigBatch(HerFamilyMethod):
    """HER as published with ``batch_scale`` times the batch: the same updates, less noisy gradients."""

    name = "her_big_batch"
    description = "HER with a 4x batch (1024 per env), an example method from outside the registry"
    Config = BigBatchConfig
    config: BigBatchConfig

    def build(self, task: str, budget: Budget, seed: int, workdir: Path | None) -> tuple[Any, Any]:
        model, curriculum = super().build(task, budget, seed, workdir)
        model.batch_size *= self.config.batch_scale
        return model, curriculum


METHODS = [HerBigBatch]
