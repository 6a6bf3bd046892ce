"""Trials: a protocol expanded into methods x seeds, each with an id hashed from its resolved settings."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocols.spec import Protocol, ProtocolError, check_seeds, load_methods_modules


@dataclass(frozen=True)
class Trial:
    """One method trained with one seed: everything a worker needs, and nothing machine-specific."""

    method: str
    """Registry name of the method."""
    seed: int
    """Training seed (Python, NumPy, torch, env and action space are seeded from it)."""
    config: Mapping[str, Any]
    """The method's resolved ``Config`` (defaults with the protocol's overrides applied), JSON-ready; a
    field removed since committed results keeps its value there (:func:`resolved_config`)."""
    overrides: Mapping[str, Any]
    """The protocol's overrides alone (what ``make_method`` is called with)."""
    task: str
    """What the method trains for."""
    total_steps: int
    """Environment steps of the whole trial."""
    stage_steps: Mapping[str, int]
    """Per-stage steps for curriculum methods (empty: the method's default split)."""
    eval_interval: int
    """Environment steps between two evaluations."""
    eval_episodes: int
    """Evaluation episodes per checkpoint."""
    eval_task: str
    """Task the reported success is measured on."""
    eval_delta: float
    """Threshold of the reported success, metres."""
    eval_seed: int
    """First seed of the evaluation episodes."""
    protocol: str
    """Name of the protocol it came from (not part of the id)."""
    base: str = ""
    """Registry name when :attr:`method` is an arm's label (see ``protocols.spec.MethodSpec``); empty
    otherwise (and then not part of the id, so earlier ids stand)."""
    module: str = ""
    """The module the method was added from (``methods.add_methods``: ``--methods-module`` or the
    protocol's ``methods_module``); empty for the suite's own methods, and then not part of the id."""

    @property
    def registry_name(self) -> str:
        """The registry name ``make_method`` is called with."""
        return self.base or self.method

    @property
    def settings(self) -> dict[str, Any]:
        """Everything that determines the trial's result, the seed included (hashed into :attr:`id`)."""
        return {
            "method": self.method,
            **({"base": self.base} if self.base else {}),
            **({"module": self.module} if self.module else {}),
            "seed": self.seed,
            "config": _jsonable(self.config),
            "task": self.task,
            "budget": {"total_steps": self.total_steps, "stage_steps": dict(sorted(self.stage_steps.items()))},
            "eval": {
                "interval": self.eval_interval,
                "episodes": self.eval_episodes,
                "task": self.eval_task,
                "delta": self.eval_delta,
                "seed": self.eval_seed,
            },
        }

    @property
    def id(self) -> str:
        """First 12 hex digits of the SHA-256 of the canonical JSON of :attr:`settings`."""
        canonical = json.dumps(self.settings, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()[:12]

    @property
    def relpath(self) -> Path:
        """Folder of the trial inside the results store: ``METHOD/seed-S``."""
        return Path(self.method) / f"seed-{self.seed}"

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict that :meth:`from_json` reads back."""
        data = dataclasses.asdict(self)
        data["config"] = _jsonable(self.config)
        data["overrides"] = _jsonable(self.overrides)
        data["stage_steps"] = dict(self.stage_steps)
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Trial:
        """Inverse of :meth:`to_json`."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def resolved_config(method: str, overrides: Mapping[str, Any], methods_module: str = "methods") -> dict:
    """The method's ``Config`` after overrides, as a JSON-ready dict (via ``make_method``), with its
    ``RETIRED`` fields at the value they had in every committed trial, so that those trials' ids stand."""
    module = importlib.import_module(methods_module)
    instance = module.make_method(method, dict(overrides))
    config = instance.config
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        retired = {name: value for name, (value, _) in getattr(config, "RETIRED", {}).items()}
        return _jsonable({**retired, **without_unset(dataclasses.asdict(config), config)})
    return _jsonable(dict(vars(config)))


def without_unset(values: Mapping[str, Any], config: Any) -> dict[str, Any]:
    """``values`` (a dataclass ``config`` as a dict) without its ``SET_ONLY`` fields left at their defaults
    (fields added after committed results, so that unset they leave earlier trial ids and saved runs alone)
    and without its ``RETIRED`` fields (removed since; a run saved with them still resumes)."""
    defaults = {f.name: f.default for f in dataclasses.fields(config)}
    unset = {name for name in getattr(config, "SET_ONLY", ()) if values.get(name, defaults[name]) == defaults[name]}
    unset |= set(getattr(config, "RETIRED", {}))
    return {k: v for k, v in values.items() if k not in unset}


def expand(
    protocol: Protocol,
    methods: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    methods_module: str = "methods",
) -> list[Trial]:
    """Trials of ``protocol`` (methods x seeds, method-major), optionally restricted by ``--methods/--seeds``.

    :raises ProtocolError: for a method not in the protocol or a bad seed list.
    """
    chosen = [m.name for m in protocol.methods]
    if methods is not None:
        unknown = [m for m in methods if m not in chosen]
        if unknown:
            raise ProtocolError(
                protocol.path, "--methods", f"{unknown} not in this protocol (it has: {', '.join(chosen)})"
            )
        if len(set(methods)) != len(methods):
            raise ProtocolError(protocol.path, "--methods", f"duplicate methods in {list(methods)}")
        chosen = [m for m in chosen if m in methods]
    seed_list = tuple(seeds) if seeds is not None else protocol.seeds
    check_seeds(seed_list, protocol.path, "--seeds" if seeds is not None else "seeds")
    load_methods_modules(protocol.methods_modules, protocol.path, "methods_module")
    sources = getattr(importlib.import_module(methods_module), "SOURCES", {})
    trials = []
    for name in chosen:
        spec = protocol.method(name)
        config = resolved_config(spec.registry_name, spec.overrides, methods_module)
        for seed in seed_list:
            trials.append(
                Trial(
                    method=name,
                    base=spec.base,
                    seed=seed,
                    config=for_seed(config, seed),
                    overrides=for_seed(_jsonable(spec.overrides), seed),
                    task=protocol.task,
                    total_steps=protocol.budget.total_steps,
                    stage_steps=dict(protocol.budget.stage_steps),
                    eval_interval=protocol.eval.interval,
                    eval_episodes=protocol.eval.episodes,
                    eval_task=protocol.eval.task,
                    eval_delta=protocol.eval.delta,
                    eval_seed=protocol.eval.seed,
                    protocol=protocol.name,
                    module=sources.get(spec.registry_name, ""),
                )
            )
    return trials


SEED_FIELD = "{seed}"
"""In ``init_from``, replaced by each trial's seed: one arm warm-starts every seed from its own state."""


def for_seed(config: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """``config`` with :data:`SEED_FIELD` in its ``init_from`` replaced by ``seed`` (a path without it, and
    so every earlier trial's id, unchanged)."""
    source = config.get("init_from")
    if not isinstance(source, str) or SEED_FIELD not in source:
        return dict(config)
    return {**config, "init_from": source.replace(SEED_FIELD, str(seed))}


def _jsonable(value: Any) -> Any:
    """Plain JSON types: mappings to dicts, tuples to lists, paths to strings."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)
