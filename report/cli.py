"""Subcommands of ``tatd`` owned by this package: ``tatd report``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_parsers(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add this package's subcommands (and ``tatd bench`` targets) to the parser."""
    report = sub.add_parser("report", help="build report.html and report.pdf from a results folder")
    report.add_argument("results", type=Path, help="results folder, e.g. results/quick")
    report.add_argument("--reps", type=int, default=2000, help="bootstrap replicates (default 2000)")
    report.add_argument(
        "--no-filmstrip", action="store_true", help="leave out the TATD-HER filmstrip (tatd probe film stores it)"
    )
    report.add_argument(
        "--reference",
        type=Path,
        help="a results folder to set beside this one (e.g. the committed results/quick): its mean final success",
    )
    report.add_argument(
        "--out", type=Path, help="folder to write the report into (default: the results folder; made if missing)"
    )
    report.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    """``tatd report RESULTS [--reference OTHER] [--out DIR]``: the report into ``DIR`` (default: RESULTS)."""
    from report.build import build, write

    if args.reps <= 0:
        raise ValueError(f"--reps: must be positive, got {args.reps}")
    if args.out is not None:
        _check_out(args.out)
    report = build(args.results, reps=args.reps, with_filmstrip=not args.no_filmstrip, reference=args.reference)
    html_path, pdf_path = write(report, args.out)
    for banner in report.banners:
        print(banner)
    for claim in report.claims:
        print(f"[{claim.status}] {claim.text}")
    for note in [*report.notes, *([report.pdf_note] if report.pdf_note else [])]:
        print(note)
    print(f"wrote {html_path} and {pdf_path}")
    return 0


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that is not a folder and cannot be made one, before anything is computed or made."""
    existing = next((p for p in (out, *out.parents) if p.exists()), None)
    if existing is None or not existing.is_dir():
        raise ValueError(f"--out: {existing if existing is not None else out} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--out: {existing} is not writable")
