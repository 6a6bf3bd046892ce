"""Subcommands of ``tatd`` owned by this package: ``tatd report``."""

from __future__ import annotations

import argparse
from pathlib import Path

from protocols import store
from protocols.argtypes import count


def add_parsers(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add this package's subcommands (and ``tatd bench`` targets) to the parser."""
    report = sub.add_parser("report", help="build report.html and report.pdf from a results folder")
    report.add_argument("results", type=Path, help="results folder, e.g. results/quick")
    report.add_argument("--reps", type=count, default=2000, help="bootstrap replicates (default 2000)")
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

    if args.out is not None:
        store.check_out_folder(args.out)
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
