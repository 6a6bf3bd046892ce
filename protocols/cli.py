"""``tatd``: the one command-line entry of the suite. Each package adds its own subcommands."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from protocols import store


def build_parser() -> argparse.ArgumentParser:
    from envs import cli as envs_cli
    from protocols import runner_cli
    from report import cli as report_cli

    parser = argparse.ArgumentParser(prog="tatd", description="TATD-HER reproduction suite")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="speed benchmarks").add_subparsers(dest="what", required=True)
    envs_cli.add_parsers(sub, bench)
    runner_cli.add_parsers(sub, bench)
    report_cli.add_parsers(sub, bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, KeyError, store.FolderBusy) as exc:  # one clear line, exit code 2
        print(f"tatd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
