"""Subcommands of ``tatd`` owned by this package."""

from __future__ import annotations

import argparse


def add_parsers(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add this package's subcommands (and ``tatd bench`` targets) to the parser."""
