"""Bad input to ``tatd``: one line on stderr naming the problem, exit code 2, and nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocols import cli


def _tree(root: Path) -> set[Path]:
    return set(root.rglob("*"))


@pytest.fixture
def place(tmp_path: Path) -> dict[str, Path]:
    """A folder, a file, and a results store whose one trial record is not JSON."""
    (tmp_path / "folder").mkdir()
    (tmp_path / "file.txt").write_text("not a folder")
    corrupt = tmp_path / "store/her/seed-0"
    corrupt.mkdir(parents=True)
    (corrupt / "trial.json").write_text("{not json")
    return {"folder": tmp_path / "folder", "file": tmp_path / "file.txt", "store": tmp_path / "store"}


CASES = [
    # (arguments, with {folder}, {file}, {store} filled in; what the line must say)
    (["probe", "hold", "--out", "{folder}/h.csv", "--episodes", "0"], "--episodes: must be >= 1, got 0"),
    (["probe", "place", "{folder}", "--out", "{folder}/p.csv", "--seed", "-1"], "--seed: must be >= 0, got -1"),
    (["demo", "--episodes", "1", "--seed", "-3"], "--seed: must be >= 0, got -3"),
    (["bench", "train", "--threads", "0"], "--threads: must be >= 1, got 0"),
    (["bench", "train", "--seconds", "-1"], "--seconds: must be > 0, got -1"),
    (["bench", "env", "--rounds", "0"], "--rounds: must be >= 1, got 0"),
    (["bench", "train", "--json", "{file}/x.json"], "--json: {file} is not a folder"),
    (["report", "{store}", "--reps", "abc"], "--reps: not an integer: 'abc'"),
    (["run", "smoke", "--nope"], "unrecognized arguments: --nope"),
    (["run", "smoke", "--out", "{file}", "--dry-run"], "--out: {file} is not a folder"),
    (["run", "{folder}", "--dry-run"], "{folder}: is a directory"),
    (["train", "her", "--steps", "100", "--task", ""], "--task: unknown task or env id ''"),
    (["probe", "place", "{file}", "--out", "{folder}/p.csv"], "{file}: not a folder"),
    (["probe", "handover", "{folder}/nope", "--out", "{folder}/p.csv"], "{folder}/nope: no such folder"),
    (["probe", "place", "{folder}", "--out", "{folder}"], "--out: {folder} is a folder, not a file"),
    (["probe", "cubes", "{folder}", "--out", "{file}/x.csv"], "--out: {file} is not a folder"),
    (["probe", "film", "{folder}"], "no filmstrip: no finished tatd_her trial in {folder}"),
    (["probe", "film", "{store}"], "{store}/her/seed-0/trial.json: not valid JSON"),
    (["status", "{store}"], "{store}/her/seed-0/trial.json: not valid JSON"),
    (["train", "her", "--steps", "100", "--env", "FetchPush-v4", "--task", "A1"], "--task: a two-cube task"),
    (["demo", "--episodes", "1", "--save", "{file}/demos"], "--save: {file} is not a folder"),
]


@pytest.mark.parametrize(("argv", "problem"), CASES, ids=[" ".join(a[:2]) + ":" + p[:16] for a, p in CASES])
def test_bad_input_is_one_line_exit_2_and_nothing_written(
    place: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], problem: str
) -> None:
    before = _tree(tmp_path)
    code = cli.main([a.format(**place) for a in argv])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert problem.format(**place) in err
    assert _tree(tmp_path) == before  # nothing written, not even a folder


def test_help_is_not_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["probe", "--help"]) == 0 and "handover" in capsys.readouterr().out


def test_convert_refuses_a_missing_source_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from protocols import convert

    assert convert.main([str(tmp_path / "nope.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'nope.csv'}: no such file or folder" in err[0]
    assert not list(tmp_path.iterdir())
