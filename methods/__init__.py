"""Every method of the comparison behind one interface (:class:`methods.base.Method`), in ``REGISTRY``.

A method of your own lives in a module of yours with a list ``METHODS`` of :class:`Method` subclasses;
:func:`add_methods` (``tatd run/methods/train --methods-module MOD``, or a protocol's ``methods_module``)
adds them to ``REGISTRY`` beside the suite's own (``methods/examples/her_big_batch.py`` is one).
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import os
import re
import sys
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

SOURCES: dict[str, str] = {}
"""Method name -> the module it was added from (:func:`add_methods`); the suite's own methods are not in it."""


class MethodsModuleError(ValueError):
    """A methods module that cannot be used: one line naming the module and the problem."""


_MODULE_NAME = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
_METHOD_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]*")


def add_methods(module_name: str) -> list[str]:
    """Import ``module_name`` and add the methods in its ``METHODS`` to :data:`REGISTRY`; their names.

    The module is found as trial processes find it: installed, on ``PYTHONPATH``, or in the current folder.
    Its methods come after the suite's, which they may not rename; adding a module again changes nothing.

    :raises MethodsModuleError: when the module cannot be imported, has no ``METHODS`` list, or lists
        something that is not a concrete :class:`Method` with a ``name``, a ``description`` and a dataclass
        ``Config``, or a method whose name another method already has.
    """
    where = f"methods module {module_name!r}"
    if not _MODULE_NAME.fullmatch(module_name):
        hint = f" (for a file, its module name: {module_name.removesuffix('.py').replace('/', '.')})"
        raise MethodsModuleError(f"{where}: not a dotted module name{hint if '/' in module_name else ''}")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)  # as the runner's trial processes have it (PYTHONPATH)
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:
        problem = " ".join(f"{type(exc).__name__}: {exc}".split())
        raise MethodsModuleError(
            f"{where} cannot be imported ({problem}); `python -c 'import {module_name}'` shows the traceback"
        ) from None
    listed = getattr(module, "METHODS", None)
    if not isinstance(listed, list | tuple) or not listed:
        raise MethodsModuleError(f"{where} has no METHODS (a non-empty list of its Method subclasses)")
    names: list[str] = []
    for cls in listed:
        name = _check_method(cls, where)
        if name in names:
            raise MethodsModuleError(f"{where}: METHODS lists {name!r} twice")
        if name in REGISTRY and REGISTRY[name] is not cls:
            owner = f"methods module {SOURCES[name]!r}" if name in SOURCES else "the suite (methods.REGISTRY)"
            raise MethodsModuleError(f"{where}: method {name!r} is already registered by {owner}; rename yours")
        names.append(name)
    for cls in listed:
        REGISTRY[cls.name] = cls
        SOURCES[cls.name] = module_name
    return names


def _check_method(cls: Any, where: str) -> str:
    """``cls.name`` once ``cls`` is a usable method class."""
    if not (isinstance(cls, type) and issubclass(cls, Method)):
        raise MethodsModuleError(f"{where}: METHODS holds {cls!r}, not a subclass of methods.base.Method")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not _METHOD_NAME.fullmatch(name):
        raise MethodsModuleError(
            f"{where}: {cls.__qualname__}.name must be a word of letters, digits, _ and - (it names the "
            f"results folder), got {name!r}"
        )
    if not isinstance(getattr(cls, "description", None), str):
        raise MethodsModuleError(f"{where}: {cls.__qualname__} has no description (one line for `tatd methods`)")
    config = getattr(cls, "Config", None)
    if not (isinstance(config, type) and dataclasses.is_dataclass(config)):
        raise MethodsModuleError(f"{where}: {cls.__qualname__}.Config must be a dataclass, got {config!r}")
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(getattr(cls, "__abstractmethods__", ())))
        raise MethodsModuleError(f"{where}: {cls.__qualname__} does not implement {missing}")
    return name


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
    "SOURCES",
    "Budget",
    "HerConfig",
    "Method",
    "MethodsModuleError",
    "Policy",
    "add_methods",
    "make_method",
    "resolve_config",
]
