"""The Makefile's user targets, with a stand-in ``tatd`` that records its arguments and exits as told."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

FAKE_TATD = """#!/bin/sh
echo "$*" >> "$TATD_LOG"
[ "$1" = run ] && exit "${RUN_RC:-0}"
exit 0
"""


def make(tmp_path: Path, *args: str, run_rc: int = 0) -> tuple[int, list[str]]:
    """``make ARGS`` in the repository with ``VENV`` in ``tmp_path`` (already set up, tatd faked): its exit
    status and the ``tatd`` command lines it ran."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True, exist_ok=True)
    tatd = venv / "bin" / "tatd"
    tatd.write_text(FAKE_TATD)
    tatd.chmod(0o755)
    stamp = venv / ".installed"
    stamp.touch()
    later = (ROOT / "pyproject.toml").stat().st_mtime + 1
    os.utime(stamp, (later, later))  # newer than pyproject.toml: make installs nothing
    log = tmp_path / "tatd.log"
    log.unlink(missing_ok=True)
    env = {**os.environ, "TATD_LOG": str(log), "RUN_RC": str(run_rc)}
    for name in ("METHOD", "YES", "PROTOCOL", "WORKERS", "MAKEFLAGS", "MFLAGS", "MAKELEVEL"):  # `make test`'s own
        env.pop(name, None)
    done = subprocess.run(
        ["make", "-s", "-C", str(ROOT), f"VENV={venv}", *args], env=env, capture_output=True, text=True, timeout=60
    )
    return done.returncode, log.read_text().splitlines() if log.exists() else []


pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")


def test_reproduce_runs_into_its_own_folder_and_reports_even_when_trials_failed(tmp_path: Path) -> None:
    assert make(tmp_path, "reproduce") == (
        0,
        [
            "run protocols/paper.toml --workers 2 --out results/local/paper",
            "probe film results/local/paper",  # the frames the report shows, stored first: the report only reads
            "report results/local/paper",
        ],
    )
    status, lines = make(tmp_path, "reproduce", run_rc=1)  # some trials failed
    assert status != 0 and lines[2] == "report results/local/paper"  # the report anyway, then make fails
    status, lines = make(tmp_path, "reproduce", run_rc=2)  # bad input, or an estimate refused without YES=1
    assert status != 0 and lines == ["run protocols/paper.toml --workers 2 --out results/local/paper"]
    _, lines = make(tmp_path, "reproduce", "YES=1", "PROTOCOL=paper_working")
    assert lines[0] == "run protocols/paper_working.toml --workers 2 --out results/local/paper_working --yes"


def test_quick_trains_beside_the_committed_results_never_into_them(tmp_path: Path) -> None:
    assert list((ROOT / "results/quick").glob("*/seed-*/trial.json"))  # the committed reference
    assert make(tmp_path, "quick", "METHOD=her") == (
        0,
        [
            "run protocols/quick.toml --workers 2 --out results/local/quick --methods her",
            "probe film results/local/quick",
            "report results/local/quick --reference results/quick",
        ],
    )
    local = "results/local/quick/her/seed-0/trial.json"
    assert subprocess.run(["git", "-C", str(ROOT), "check-ignore", "-q", local]).returncode == 0  # git ignores it
