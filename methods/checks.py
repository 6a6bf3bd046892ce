"""Checks of a method config's settings: each raises ``ValueError`` with one line naming the setting.

A config's ``__post_init__`` runs them on every field, so a bad value is refused where the config is made
(``tatd train --set``, a protocol file at load time), before anything trains or is written.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any


def _number(config: Any, name: str) -> float:
    value = getattr(config, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def integers(config: Any, minimum: int, *names: str) -> None:
    """Each of ``names`` is an integer >= ``minimum``."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        if value < minimum:
            raise ValueError(f"{name} must be >= {minimum}, got {value}")


def positive(config: Any, *names: str) -> None:
    """Each of ``names`` is a finite number > 0."""
    for name in names:
        if not _number(config, name) > 0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)!r}")


def non_negative(config: Any, *names: str) -> None:
    """Each of ``names`` is a finite number >= 0."""
    for name in names:
        if not _number(config, name) >= 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(config, name)!r}")


def within(config: Any, name: str, low: float, high: float, *, open_low: bool = False, open_high: bool = False) -> None:
    """``name`` is a finite number in the interval from ``low`` to ``high`` (closed unless said open)."""
    value = _number(config, name)
    if value < low or value > high or (open_low and value == low) or (open_high and value == high):
        interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
        raise ValueError(f"{name} must be in {interval}, got {getattr(config, name)!r}")


def flags(config: Any, *names: str) -> None:
    """Each of ``names`` is true or false."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")


def one_of(config: Any, name: str, choices: Iterable[str]) -> None:
    """``name`` is one of ``choices``."""
    value, allowed = getattr(config, name), tuple(choices)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
