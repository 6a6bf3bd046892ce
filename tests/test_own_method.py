"""A method of one's own (issue #19, item 5): a module's ``METHODS`` join the registry beside the suite's
(``--methods-module`` or a protocol's ``methods_module``) and run through ``tatd run`` and ``tatd report``,
their trials recording the module they came from."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

import methods
from protocols import cli
from protocols.spec import load_protocol, registry_checker
from protocols.trials import expand

EXAMPLE = "methods.examples.her_big_batch"
EXAMPLE_FILE = Path(methods.__file__).parent / "examples" / "her_big_batch.py"
SMOKE_SIZES = "n_envs = 1\nepisodes_per_env = 1\ngradient_steps = 2\nbatch_per_env = 32\nbuffer_size = 5_000\n"
PROTOCOL = f"""
name = "own"
seeds = [0]
methods_module = "{EXAMPLE}"

[budget]
total_steps = 450

[eval]
interval = 150
episodes = 2

[cost]
steps_per_second = 100.0

[methods.her]
{SMOKE_SIZES}
[methods.her_big_batch]
{SMOKE_SIZES}"""
"""The smoke protocol's sizes: HER and the README's example method beside it (one seed, 450 steps each)."""
MODULE_LINE = f'methods_module = "{EXAMPLE}"'


@pytest.fixture(autouse=True)
def suite_registry(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """The real methods; what a test adds to the registry of this process is taken out after it."""
    monkeypatch.delenv("TATD_METHODS_MODULE", raising=False)
    registry, sources = dict(methods.REGISTRY), dict(methods.SOURCES)
    yield
    methods.REGISTRY.clear()
    methods.REGISTRY.update(registry)
    methods.SOURCES.clear()
    methods.SOURCES.update(sources)


def protocol_file(tmp_path: Path, text: str = PROTOCOL, name: str = "own.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def tatd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "protocols.cli", *args], capture_output=True, text=True, timeout=600, check=False
    )


def test_the_example_runs_beside_her_through_tatd_run_and_tatd_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    out = tmp_path / "results"
    run = tatd("run", str(protocol_file(tmp_path)), "--workers", "1", "--out", str(out))
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 done, 0 already done, 0 failed" in run.stdout
    record = json.loads((out / "her_big_batch/seed-0/trial.json").read_text())
    assert record["status"] == "done" and record["env_steps"] == 450
    assert record["settings"]["module"] == record["trial"]["module"] == EXAMPLE  # in the trial's id too
    assert record["settings"]["config"]["batch_scale"] == 4
    source = record["method_source"]
    assert source["module"] == EXAMPLE and Path(source["file"]).resolve() == EXAMPLE_FILE.resolve()
    assert source["sha256"] == hashlib.sha256(EXAMPLE_FILE.read_bytes()).hexdigest()
    her = json.loads((out / "her/seed-0/trial.json").read_text())
    assert "module" not in her["settings"] and "method_source" not in her
    plain = PROTOCOL.replace(MODULE_LINE, "").split("[methods.her_big_batch]")[0]
    assert her["id"] == expand(load_protocol(protocol_file(tmp_path, plain, "plain.toml")))[0].id  # her's id stands

    report = tatd("report", str(out), "--reps", "200", "--no-filmstrip")
    assert report.returncode == 0, report.stdout + report.stderr
    html = (out / "report.html").read_text()
    assert "<td>her</td>" in html and "<td>her_big_batch</td>" in html
    rows = {r["method"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert list(rows) == ["her", "her_big_batch"]  # the suite's in the paper's order, then one's own
    assert rows["her_big_batch"]["name"] == f"her_big_batch ({EXAMPLE})" and rows["her"]["name"] == "HER"
    assert rows["her_big_batch"]["seeds done"] == "1/1"
    assert f"her_big_batch: a method from outside the suite, from {EXAMPLE} (sha256 {source['sha256'][:12]})" in (
        report.stdout
    )
    assert "MIXED CODE" not in html


def test_the_example_samples_batch_scale_times_her_s_batch() -> None:
    from methods.base import Budget

    assert methods.add_methods(EXAMPLE) == ["her_big_batch"] == methods.add_methods(EXAMPLE)  # again: no change
    sizes = {"n_envs": 1, "episodes_per_env": 1, "batch_per_env": 32}
    for name, batch in (("her", 32), ("her_big_batch", 128)):
        model, _ = methods.make_method(name, sizes).build("T", Budget(450, 150), 0, None)  # type: ignore[attr-defined]
        assert model.batch_size == batch
        model.env.close()
    with pytest.raises(ValueError, match="batch_scale must be >= 1, got 0"):
        methods.make_method("her_big_batch", {"batch_scale": 0})
    with pytest.raises(ValueError, match="n_envs must be >= 1"):  # and HER's own settings, by HER's checks
        methods.make_method("her_big_batch", {"n_envs": 0})


def test_methods_module_option_of_run_and_methods(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["methods", "--methods-module", EXAMPLE]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[: len(methods.PAPER_ORDER)] == [
        f"{n:18s} {methods.REGISTRY[n].description}" for n in methods.PAPER_ORDER
    ]
    assert listed[-1].startswith("her_big_batch ") and listed[-1].endswith(f"[{EXAMPLE}]")

    by_key = expand(load_protocol(protocol_file(tmp_path), registry_checker()))
    flagged = protocol_file(tmp_path, PROTOCOL.replace(MODULE_LINE, ""), "flagged.toml")
    out = tmp_path / "results"
    assert cli.main(["run", str(flagged), "--methods-module", EXAMPLE, "--dry-run", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for trial in by_key:  # the same trials (ids) whichever way the module is named
        assert f"{trial.id}  {trial.method:<18} seed 0" in printed
    assert f"--methods-module {EXAMPLE} --backend ray" in printed  # the Ray command names it too
    assert not out.exists()


def test_tatd_train_takes_the_method_and_records_its_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    sizes = [f"--set={line.replace(' ', '')}" for line in SMOKE_SIZES.splitlines()]
    out = tmp_path / "run"
    args = ["train", "her_big_batch", "--steps", "150", "--eval-interval", "150", "--eval-episodes", "1"]
    assert cli.main([*args, *sizes, "--methods-module", EXAMPLE, "--out", str(out)]) == 0
    meta = json.loads((out / "her_big_batch" / "seed-0" / "trial.json").read_text())
    assert meta["method_source"]["module"] == EXAMPLE and meta["settings"]["config"]["batch_scale"] == 4
    assert (out / "her_big_batch" / "seed-0" / meta["policy_file"]).exists()


ZERO = '[methods.zero]\nmethod = "her_big_batch"\nbatch_scale = 0\n'


@pytest.mark.parametrize(
    ("flag", "line", "extra", "problem"),
    [
        (
            "nope_no_such_module",
            "",
            "",
            "--methods-module: methods module 'nope_no_such_module' cannot be imported "
            "(ModuleNotFoundError: No module named 'nope_no_such_module'); `python -c 'import nope_no_such_module'`",
        ),
        (
            "clash_methods",
            "",
            "",
            "--methods-module: methods module 'clash_methods': method 'her' is already "
            "registered by the suite (methods.REGISTRY); rename yours",
        ),
        ("methods.base", "", "", "methods module 'methods.base' has no METHODS"),
        ("mine/my_methods.py", "", "", "not a dotted module name (for a file, its module name: mine.my_methods)"),
        (
            "",
            'methods_module = "nope_no_such_module"',
            "",
            "own.toml: methods_module: methods module 'nope_no_such_module' cannot be imported",
        ),
        (
            "",
            'methods_module = ["clash_methods"]',
            "",
            "own.toml: methods_module: methods module 'clash_methods': method 'her' is already registered",
        ),
        ("", "methods_module = 3", "", "own.toml: methods_module: must be a module name or a list of them, got 3"),
        ("", "", "", "own.toml: methods.her_big_batch: unknown method 'her_big_batch'; known: tatd_her"),
        ("", MODULE_LINE, ZERO, "own.toml: methods.zero: method 'her_big_batch': batch_scale must be >= 1, got 0"),
    ],
)
def test_a_bad_methods_module_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, line: str, extra: str, problem: str
) -> None:
    path = protocol_file(tmp_path, PROTOCOL.replace(MODULE_LINE, line) + extra)
    out = tmp_path / "results"
    assert cli.main(["run", str(path), *(["--methods-module", flag] if flag else []), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("tatd run: error: ")
    assert problem in err
    assert not out.exists()


def test_the_report_warns_when_one_method_ran_two_versions_of_its_code() -> None:
    from report.build import outside_methods

    trials = pd.DataFrame(
        {
            "method": ["her", "mine", "mine"],
            "method_module": [None, "pkg.mine", "pkg.mine"],
            "method_sha256": [None, "a" * 64, "b" * 64],
        }
    )
    notes, banners = outside_methods(trials)
    assert notes == [
        f"mine: a method from outside the suite, from pkg.mine (sha256 {'a' * 12}), pkg.mine (sha256 {'b' * 12})."
    ]
    assert len(banners) == 1 and banners[0].startswith("MIXED CODE: the 2 trials of mine ran 2 versions")
    assert outside_methods(trials.iloc[:2]) == (
        [f"mine: a method from outside the suite, from pkg.mine (sha256 {'a' * 12})."],
        [],
    )


def test_the_readme_shows_the_example_as_it_is() -> None:
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Your own method\n", 1)[1]
    shown = section.split("```python\n", 1)[1].split("```\n", 1)[0]
    code = EXAMPLE_FILE.read_text()
    assert shown == code[code.index("from __future__") :]
    assert len(shown.splitlines()) <= 40
