"""``tatd``: the one command-line entry of the suite. Each package adds its own subcommands.

Bad input ends in one line on stderr naming the problem, and exit code 2, before anything is written: the
parser's own errors (:class:`OneLineParser`), the argument types of :mod:`protocols.argtypes`, and the errors
:func:`main` turns into that line (a bad value, a missing or misplaced file or folder, a folder another run
holds)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import NoReturn

from protocols import store


class OneLineParser(argparse.ArgumentParser):
    """argparse's parser with its errors in one line (argparse prints the usage first): what is wrong and
    where the help is. Its subcommands' parsers are of this class too (``add_subparsers`` makes them so)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from envs import cli as envs_cli
    from protocols import runner_cli
    from report import cli as report_cli

    parser = OneLineParser(prog="tatd", description="TATD-HER reproduction suite")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="speed benchmarks").add_subparsers(dest="what", required=True)
    envs_cli.add_parsers(sub, bench)
    runner_cli.add_parsers(sub, bench)
    report_cli.add_parsers(sub, bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # the parser's error (its line printed) or --help: its exit code, returned
        return stop.code if isinstance(stop.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, store.FolderBusy, *MISPLACED) as exc:  # one clear line, exit code 2
        print(f"tatd {args.command}: error: {_line(exc)}", file=sys.stderr)
        return 2


MISPLACED = (FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError, PermissionError)
"""The OS errors of a path given wrong (missing, a file for a folder or the reverse, not ours to write): bad
input. Any other OS error (a full disk, a lost connection) is not, and keeps its traceback and exit code 1."""


def _line(exc: BaseException) -> str:
    """The error as one line: an OS error as its file (and the second file, as of a rename) and what is wrong."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        second = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        return f"{exc.filename}{second}: {exc.strerror.lower()}"
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
