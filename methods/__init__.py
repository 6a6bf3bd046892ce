"""Every method of the comparison behind one interface (:class:`methods.base.Method`), in ``REGISTRY``."""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from typing import Any, Union, get_args, get_origin, get_type_hints

from methods.base import Budget, Method, Policy
from methods.her_family import HerConfig, HerFamilyMethod
from methods.ppo import PPOMethod

_PAPER_LR = {"actor_lr": 3e-4, "critic_lr": 1e-4}
_TATD = {**_PAPER_LR, "stages": ("A1", "A2", "T"), "delta_start": 0.05, "delta_end": 0.005}


def _her_method(name: str, description: str, defaults: Mapping[str, Any]) -> type[HerFamilyMethod]:
    attrs: dict[str, Any] = {"name": name, "description": description, "defaults": dict(defaults)}
    return types.new_class(name, (HerFamilyMethod,), {}, lambda ns: ns.update(attrs))


_METHODS: list[type[Method]] = [
    _her_method("tatd_her", "TATD-HER: curriculum A1 -> A2 -> T, delta 5 cm -> 0.5 cm per stage (eq. 1), HER", _TATD),
    _her_method(
        "reward_shaping",
        "DDPG+HER on T with potential-based staged-distance shaping (Ng et al. 1999)",
        {"shaping_scale": 10.0},
    ),
    _her_method(
        "overcoming",
        "Nair et al. 2018: DDPG+HER + 100 scripted demos, BC loss with Q-filter",
        {"demos": 100, "batch_per_env": 128},
    ),
    _her_method(
        "her",
        "HER as published (baselines' settings: lr 1e-3, 40 updates per cycle, 'future' k=4) on T at 0.5 cm",
        {},
    ),
    _her_method("ddpg", "DDPG on T at 0.5 cm, the same core without relabelling", {"her_k": 0}),
    PPOMethod,
    _her_method(
        "tatd_her_no_tatd",
        "Ablation: TATD-HER's settings (learning rates and updates) without the curriculum: T at 0.5 cm throughout",
        _PAPER_LR,
    ),
    _her_method("tatd_her_no_her", "Ablation: TATD-HER's curriculum without HER relabelling", {**_TATD, "her_k": 0}),
    _her_method(
        "tatd_her_no_ta",
        "Ablation (beyond the paper): delta annealing on T only, no auxiliary tasks",
        {**_TATD, "stages": ("T",)},
    ),
    _her_method(
        "tatd_her_no_td",
        "Ablation (beyond the paper): A1 -> A2 -> T at a fixed 0.5 cm",
        {**_TATD, "delta_start": 0.005},
    ),
]
REGISTRY: dict[str, type[Method]] = {m.name: m for m in _METHODS}
PAPER_ORDER: tuple[str, ...] = tuple(REGISTRY)
"""The paper's Fig. 1(d) order, then the two extra ablations: the registry is kept in that order."""


def _coerce(name: str, key: str, value: Any, hint: Any) -> Any:
    """Check an override against its field's type; TOML arrays become tuples. No ``eval``."""
    origin = get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"method {name!r}: setting {key!r} must be a list, got {value!r}")
        inner = get_args(hint)[0]
        return tuple(_coerce(name, key, v, inner) for v in value)
    if origin in (Union, types.UnionType):
        return value
    if hint is bool and not isinstance(value, bool):
        raise ValueError(f"method {name!r}: setting {key!r} must be true or false, got {value!r}")
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"method {name!r}: setting {key!r} must be an integer, got {value!r}")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"method {name!r}: setting {key!r} must be a number, got {value!r}")
        return float(value)
    if hint is str and not isinstance(value, str):
        raise ValueError(f"method {name!r}: setting {key!r} must be a string, got {value!r}")
    return value


def resolve_config(name: str, overrides: Mapping[str, Any] | None = None) -> Any:
    """The method's frozen config: its dataclass defaults, the method's own defaults, then ``overrides``.

    :raises ValueError: (one line) for an unknown method or setting, a value of the wrong type, or one out
        of its range (every config checks all its fields when made).
    """
    if name not in REGISTRY:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(REGISTRY)}")
    cls = REGISTRY[name]
    hints = get_type_hints(cls.Config)
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    merged = {**getattr(cls, "defaults", {}), **(overrides or {})}
    retired = getattr(cls.Config, "RETIRED", {})
    gone = sorted(set(merged) & set(retired))
    if gone:
        raise ValueError(f"method {name!r}: setting {gone[0]!r} was removed: {retired[gone[0]][1]}")
    unknown = sorted(set(merged) - fields)
    if unknown:
        raise ValueError(f"method {name!r}: unknown setting(s) {', '.join(unknown)}")
    values = {k: _coerce(name, k, v, hints[k]) for k, v in merged.items()}
    try:
        return cls.Config(**values)
    except ValueError as exc:  # the config's own range checks (its __post_init__)
        raise ValueError(f"method {name!r}: {exc}") from None


def make_method(name: str, overrides: Mapping[str, Any] | None = None) -> Method:
    """A ready-to-train method by registry name, with setting overrides (e.g. from a protocol file)."""
    return REGISTRY[name](resolve_config(name, overrides)) if name in REGISTRY else resolve_config(name)


__all__ = [
    "PAPER_ORDER",
    "REGISTRY",
    "Budget",
    "HerConfig",
    "Method",
    "Policy",
    "make_method",
    "resolve_config",
]
