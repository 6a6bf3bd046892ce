"""Argument types of the ``tatd`` subcommands (argparse ``type=``): a bad value is the parser's one-line error,
exit code 2, before the command runs. Free of the suite's other modules, so every package's CLI can use them."""

from __future__ import annotations

import argparse


def count(text: str) -> int:
    """An argument type: an integer >= 1 (episodes, rounds, threads, envs)."""
    return _bounded(text, 1)


def natural(text: str) -> int:
    """An argument type: an integer >= 0 (a reset seed)."""
    return _bounded(text, 0)


def positive(text: str) -> float:
    """An argument type: a number > 0 (seconds)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _bounded(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
    return value
