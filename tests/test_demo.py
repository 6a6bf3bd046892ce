"""The scripted demonstrator: success at 0.5 cm on every task, demo arrays, saving, and ``tatd demo``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from envs import NOMINAL_DELTA, TASKS, cli, sparse_reward
from envs.demo import ScriptedDemonstrator, collect_demos, save_demos

EPISODES = 20
SEED = 1000


@pytest.mark.parametrize("task", TASKS)
def test_demonstrator_succeeds_at_nominal_delta(task: str) -> None:
    demos = collect_demos(task, EPISODES, SEED)
    assert demos["success"].mean() >= 0.95
    final = sparse_reward(demos["achieved_goal"][:, -1], demos["desired_goal"][:, -1], task, NOMINAL_DELTA)
    np.testing.assert_array_equal(final == 0.0, demos["success"])


def test_demo_arrays() -> None:
    demos = collect_demos("T", 2, 0)
    assert demos["obs"].shape == (2, 151, 40)
    assert demos["achieved_goal"].shape == demos["desired_goal"].shape == (2, 151, 6)
    assert demos["actions"].shape == (2, 150, 4) and np.all(np.abs(demos["actions"]) <= 1.0)
    assert demos["success"].shape == (2,) and demos["success"].dtype == bool
    recomputed = sparse_reward(demos["achieved_goal"][:, 1:], demos["desired_goal"][:, 1:], "T", NOMINAL_DELTA)
    np.testing.assert_array_equal(demos["rewards"], recomputed)


def test_save_demos_round_trip(tmp_path: Path) -> None:
    demos = collect_demos("A1", 1, 3)
    path = save_demos(tmp_path / "sub" / "a1.npz", demos)
    with np.load(path) as loaded:
        assert set(loaded.files) == set(demos)
        for key, value in demos.items():
            np.testing.assert_array_equal(loaded[key], value)


def test_demonstrator_rejects_unknown_task() -> None:
    with pytest.raises(ValueError, match="unknown task"):
        ScriptedDemonstrator("B")
    with pytest.raises(ValueError, match="episodes"):
        collect_demos("T", 0, 0)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tatd")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench").add_subparsers(dest="what", required=True)
    cli.add_parsers(sub, bench)
    return parser


def test_cli_demo_and_bench(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = _parser().parse_args(["demo", "--task", "A2", "--episodes", "2", "--save", str(tmp_path / "d.npz")])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "demo A2: success 2/2" in out and (tmp_path / "d.npz").exists()
    args = _parser().parse_args(["bench", "env", "--steps", "20", "--rounds", "1"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "TwoCube-T-v0" in out and "FetchPickAndPlace-v4" in out and "ratio" in out
