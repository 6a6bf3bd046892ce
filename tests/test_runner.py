"""The runner: evaluation, local runs, resume, failure isolation, kill -9, status, and Ray."""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import pickle
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
import pytest
from fake_methods import ENV_ID, GainPolicy

from envs.two_cube import DIAGNOSTIC_KEYS, TwoCubeEnv
from protocols import cli, store
from protocols.evaluation import CHECKPOINT_KEYS, CheckpointEvaluator, Evaluator, evaluate, summarise
from protocols.runner import RunOptions, run
from protocols.spec import load_protocol, registry_checker
from protocols.trials import Trial, expand

FIXTURES = Path(__file__).parent / "fixtures"

FAKE = (FIXTURES / "fake.toml").read_text()


@pytest.fixture(autouse=True)
def fake_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """Trial processes import the fake methods too."""
    monkeypatch.setenv("TATD_METHODS_MODULE", "fake_methods")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(FIXTURES), str(Path.cwd())]))


def protocol_file(tmp_path: Path, text: str = FAKE, **replace: str) -> Path:
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "proto.toml"
    path.write_text(text)
    return path


def cli_process(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "protocols.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def starts(marker: Path) -> list[str]:
    return (marker / "starts.txt").read_text().splitlines() if (marker / "starts.txt").exists() else []


@contextlib.contextmanager
def local_ray(num_cpus: int) -> Iterator[None]:
    """A local Ray whose workers import the fake methods, shut down on leaving."""
    ray = pytest.importorskip("ray")
    ray.init(
        num_cpus=num_cpus,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"]}},
    )
    try:
        yield
    finally:
        ray.shutdown()


# --- evaluation -------------------------------------------------------------------------------------


def _steps_short_of(goal: np.ndarray, delta: float = 0.005, steps: int = 10) -> int:
    """Steps of an episode of FakeReach-v0 that end ``delta`` or farther from ``goal`` when every axis moves
    0.05 a step toward it (``GainPolicy(1.0)``): the episode's return is minus this."""
    return sum(float(np.linalg.norm(np.maximum(np.abs(goal) - 0.05 * k, 0.0))) >= delta for k in range(1, steps + 1))


def test_evaluate_counts_nominal_success_at_the_last_step() -> None:
    env = gym.make(ENV_ID)
    goals = [env.reset(seed=5 + i)[0]["desired_goal"] for i in range(12)]
    expected_return = -float(np.mean([_steps_short_of(g) for g in goals]))
    assert expected_return < -1.0  # the seeded goals need several steps: the return is not trivially 0
    assert evaluate(GainPolicy(1.0), ENV_ID, 12, seed=5) == pytest.approx(
        {
            "success": 1.0,
            "mean_return": expected_return,
            "mean_length": 10.0,
            "episodes": 12.0,
            "final_distance": 0.0,
            "success_5cm": 1.0,  # and no cube diagnostics: the fake env's family has none
        },
        abs=1e-6,
        nan_ok=True,
    )
    assert evaluate(GainPolicy(0.0), ENV_ID, 12, seed=5)["success"] == 0.0
    # a loose delta makes is_success easy, but success counts is_success_nominal (0.5 cm)
    half = GainPolicy(0.3)
    loose = evaluate(half, ENV_ID, 20, seed=5, delta=0.2, success_key="is_success")
    nominal = evaluate(half, ENV_ID, 20, seed=5, delta=0.2)
    assert loose["success"] > nominal["success"]


def test_evaluate_same_seeded_episodes_whatever_the_batch() -> None:
    policy = GainPolicy(0.35)
    one = summarise(Evaluator(ENV_ID, batch=1).episodes(policy, 13, seed=100))
    many = summarise(Evaluator(ENV_ID, batch=5).episodes(policy, 13, seed=100))
    assert one == pytest.approx(many, rel=0, abs=0, nan_ok=True)  # equal
    assert 0.0 < one["success"] < 1.0
    # episode i is reset with seed + i: 13 episodes from 100 contain the 12 from 101
    later = summarise(Evaluator(ENV_ID).episodes(policy, 12, seed=101))
    ok_first = summarise(Evaluator(ENV_ID).episodes(policy, 1, seed=100))["success"]
    assert one["success"] * 13 == pytest.approx(ok_first + later["success"] * 12)


def test_evaluate_falls_back_to_is_success_on_fetch() -> None:
    class Reach(GainPolicy):
        def act(self, obs, deterministic=True):
            move = np.clip(10 * (obs["desired_goal"] - obs["achieved_goal"]), -1, 1)
            return np.concatenate([move, np.zeros((*move.shape[:-1], 1))], axis=-1)

    result = evaluate(Reach(1.0), "FetchReach-v4", 3, seed=0)
    assert result["success"] == 1.0 and result["mean_length"] == 50.0
    assert result["final_distance"] < 0.05 and result["success_5cm"] == 1.0
    assert not set(DIAGNOSTIC_KEYS) & set(result)  # the cube diagnostics are the two-cube family's
    still = evaluate(GainPolicy(0.0), "FetchReach-v4", 3, seed=0)
    assert still["success"] == 0.0 and still["final_distance"] > 0.05


class Scripted(GainPolicy):
    """The scripted demonstrator for ``task`` as a policy on one env copy, a fresh script per episode."""

    def __init__(self, task: str) -> None:
        from envs.demo import ScriptedDemonstrator

        self.demo, self.t = ScriptedDemonstrator(task), 0

    def act(self, obs, deterministic=True):
        import envs

        if self.t % envs.MAX_EPISODE_STEPS == 0:
            self.demo.reset()
        self.t += 1
        return self.demo.act({k: v[0] for k, v in obs.items()})[None]


def test_final_distance_counts_the_cubes_the_task_needs() -> None:
    for task in ("A1", "A2"):
        evaluator = Evaluator(task, batch=1)  # the script acts on one env copy
        solved = evaluator.summarise(evaluator.episodes(Scripted(task), 1, seed=3))  # with the family's diagnostics
        assert solved == summarise(
            evaluator.episodes(Scripted(task), 1, seed=3),
            cast("type[TwoCubeEnv]", type(evaluator.envs[0].unwrapped)).episode_diagnostics,
        )
        assert solved["success"] == 1.0 and solved["final_distance"] < 0.005 and solved["success_5cm"] == 1.0
        assert solved["dist_cube1"] < 0.005
        # A1's cube-2 target is its start: solving A1 leaves it there; A2 needs it moved to its target
        assert solved["moved_cube2"] == (1.0 if task == "A2" else 0.0) and solved["dist_cube2"] < 0.005

    # a still arm leaves every cube at its start, at least MIN_SEPARATION (8 cm) from its target
    class Still(GainPolicy):
        def act(self, obs, deterministic=True):
            return np.zeros((len(obs["observation"]), 4), dtype=np.float32)

    evaluator = Evaluator("A1")
    still = evaluator.summarise(evaluator.episodes(Still(0.0), 4, seed=3))
    assert still["final_distance"] >= 0.08 and still["success_5cm"] == 0.0
    assert still["dist_cube1"] >= 0.08 and still["moved_cube2"] == 0.0


def test_checkpoint_scores_the_stage_beside_the_evaluation_task() -> None:
    scorer = CheckpointEvaluator("T", episodes=1, seed=3)
    try:
        m = scorer(Scripted("A1"), "A1")  # solves A1 only: on T, cube 2 stays where it starts
        assert m["success_stage"] == 1.0 and m["final_distance_stage"] < 0.005 and m["success_5cm_stage"] == 1.0
        assert m["success"] == 0.0 and m["final_distance"] >= 0.05 and m["success_5cm"] == 0.0
        assert m["dist_cube1"] < 0.005 and m["dist_cube2"] >= 0.08 and m["moved_cube2"] == 0.0  # the per-cube why
        same = scorer(Scripted("A1"), None)  # no stage: the twins are the evaluation task's own numbers
        assert same["final_distance_stage"] == same["final_distance"] and same["success_stage"] == same["success"]
    finally:
        scorer.close()


# --- local runs -------------------------------------------------------------------------------------


def test_evals_csv_keeps_every_checkpoint_diagnostic() -> None:
    diagnostics = {k for k in (*CHECKPOINT_KEYS, *DIAGNOSTIC_KEYS) if k not in ("success", "mean_return")}
    assert diagnostics | {f"{k}_stage" for k in diagnostics} <= set(store.DIAGNOSTIC_COLUMNS)
    assert not set(store.DIAGNOSTIC_COLUMNS) & set(store.EVAL_COLUMNS)
    # another family's diagnostics follow the known columns, as it names them
    text = store.evals_csv([{"step": 1, "success": 0.5, "dist_peg": 0.02}, {"step": 2, "peg_in": 1.0}])
    header, first, second = text.splitlines()
    assert header.split(",") == [*store.EVALS_HEADER, "dist_peg", "peg_in"]
    assert first.endswith(",0.02,") and second.endswith(",,1.0")


def test_local_run_stores_everything_and_resume_skips(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    marker.mkdir()
    path = protocol_file(tmp_path, **{"[methods.fake_flat]": f"[methods.fake_flat]\nmarker_dir = '{marker}'"})
    protocol = load_protocol(path, registry_checker("fake_methods"))
    trials = expand(protocol, methods_module="fake_methods")
    out = tmp_path / "out"
    summary = run(trials, RunOptions(out=out, workers=2, methods_module="fake_methods"))
    assert summary.ok and len(summary.done) == 4
    record = json.loads((out / "fake_flat/seed-1/trial.json").read_text())
    assert record["status"] == "done" and record["id"] == trials[3].id
    assert record["settings"]["seed"] == 1 and record["versions"]["numpy"] == np.__version__
    assert record["policy_file"] == "policy.pt" and (out / "fake_flat/seed-1/policy.pt").exists()
    assert record["env_steps"] == 400 and record["wall_time_s"] > 0 and record["threads"] == 1
    from methods.core import native_bf16

    assert record["bf16_native"] is native_bf16()  # this machine's: which precision a bf16 trial ran in
    rows = store.read_evals(out / "fake_curriculum/seed-0/evals.csv")
    assert [int(r["step"]) for r in rows] == [100, 200, 300, 400]
    assert [r["stage"] for r in rows] == ["A1", "A2", "T", "T"]
    assert float(rows[2]["delta"]) == pytest.approx(0.0275)  # stage T halfway through its difficulty ramp
    assert float(rows[-1]["success"]) >= float(rows[0]["success"])
    log = (out / "fake_curriculum/seed-0/train.log").read_text()
    assert "step 400: success" in log and "step 300: success" in log
    assert "at its training delta 2.75 cm" in log  # stage T's ramp: the stage's success at the delta it trains at
    assert not list(out.rglob(".*.tmp"))  # no leftovers of atomic writes
    assert sorted(starts(marker)) == ["fake_flat 0", "fake_flat 1"]
    # rerun: everything is skipped, nothing is retrained
    again = run(trials, RunOptions(out=out, workers=2, methods_module="fake_methods"))
    assert len(again.skipped) == 4 and not again.done
    assert len(starts(marker)) == 2


def test_the_checkpoint_line_names_the_delta_of_each_success() -> None:
    from protocols.worker import checkpoint_line

    row = {"step": 950, "success": 0.0, "stage": "A1", "delta": 0.04, "success_stage": 0.06}
    assert checkpoint_line(row, 0.005) == "step 950: success 0.000 at 0.5 cm (stage A1: 0.060)"
    line = checkpoint_line({**row, "success_delta_stage": 0.56}, 0.005)
    assert line == "step 950: success 0.000 at 0.5 cm (stage A1: 0.060; at its training delta 4 cm: 0.560)"
    # a stage already at the nominal delta: the two numbers are one, printed once
    assert "training delta" not in checkpoint_line({**row, "delta": 0.005, "success_delta_stage": 0.06}, 0.005)


def test_a_run_without_out_goes_to_a_local_folder_not_a_committed_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = protocol_file(tmp_path)
    monkeypatch.chdir(tmp_path)
    name = tomllib.loads(path.read_text())["name"]
    assert cli.main(["run", str(path), "--methods", "fake_flat", "--seeds", "0"]) == 0
    assert (tmp_path / "results/local" / name / "fake_flat/seed-0/trial.json").is_file()
    assert not (tmp_path / "results" / name).exists()


def test_runs_of_other_seeds_write_into_one_store_side_by_side(tmp_path: Path) -> None:
    """Two processes, one store, a seed each (a cluster's array jobs): the second runs while the first does."""
    path = protocol_file(tmp_path, **{"final_gain = 0.9": "final_gain = 0.9\nsleep_s = 30.0"})
    out = tmp_path / "out"
    first = cli_process("run", str(path), "--methods", "fake_flat", "--seeds", "0", "--workers", "1", "--out", str(out))
    try:
        wait_for(lambda: store.trial_state(out / "fake_flat/seed-0").status == "running")
        args = ("--methods", "fake_curriculum", "--seeds", "1", "--workers", "1", "--out", str(out))
        second = cli_process("run", str(path), *args)
        printed = second.communicate(timeout=600)[0]
        assert second.returncode == 0 and "1 done, 0 already done, 0 failed" in printed, printed
        assert first.poll() is None  # fake_flat seed 0 (30 s a checkpoint) still runs beside it
    finally:
        first.kill()
        first.wait()
    assert store.trial_state(out / "fake_curriculum/seed-1").status == "done"


def test_a_store_on_a_filesystem_without_locks_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def no_locks(fd: int, operation: int) -> None:
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(store.fcntl, "flock", no_locks)
    out = tmp_path / "out"
    assert cli.main(["run", str(protocol_file(tmp_path)), "--out", str(out), "--seeds", "0", "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tatd run: error: ") and "does not lock files (flock: No locks available)" in err
    assert err.count("\n") == 1 and not out.exists()


def test_a_trial_another_run_holds_is_left_to_it_and_the_rest_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, out = protocol_file(tmp_path), tmp_path / "out"
    args = ["run", str(path), "--out", str(out), "--workers", "2"]
    held = ["fake_curriculum/seed-0", "fake_flat/seed-0"]
    with store.trial_locks(out, held) as busy:  # seed 0 of both methods: another run's
        assert busy == {}
        assert cli.main(args) == 0
        assert [p.name for p in (out / "fake_flat/seed-0").iterdir()] == [".lock"]  # untouched
    printed = capsys.readouterr().out
    holder = f"{socket.gethostname()} {os.getpid()}"
    assert "2 done, 0 already done, 0 failed, 2 left to another run writing them" in printed
    assert f"  elsewhere fake_flat seed 0: run by host pid {holder}" in printed
    assert {(t.method, t.seed) for t in store.scan(out) if t.status == "done"} == {
        ("fake_curriculum", 1),
        ("fake_flat", 1),
    }
    assert cli.main(args) == 0  # released: the rerun runs them and skips the others
    assert "2 done, 2 already done, 0 failed" in capsys.readouterr().out
    with store.trial_locks(out, held):  # a run that finished them and goes on with others: done is done
        assert cli.main(args) == 0
    assert "0 done, 4 already done, 0 failed" in capsys.readouterr().out


def test_a_failing_trial_is_recorded_and_the_others_go_on(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = protocol_file(tmp_path, **{"final_gain = 0.9": "fail_at_step = 200"})
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--workers", "2"]) == 1
    printed = capsys.readouterr().out
    assert "2 done, 0 already done, 2 failed" in printed
    assert "FAILED fake_flat seed 0: RuntimeError: fake failure at step 200" in printed
    failed = json.loads((out / "fake_flat/seed-0/trial.json").read_text())
    assert failed["status"] == "failed" and "fake failure at step 200" in failed["traceback"]
    assert "Traceback" in failed["traceback"]
    assert failed["protocol_methods"] == ["fake_curriculum", "fake_flat"]  # the report's order
    assert json.loads((out / "fake_curriculum/seed-1/trial.json").read_text())["status"] == "done"
    assert cli.main(["status", str(out)]) == 0
    status = capsys.readouterr().out
    assert "2 done, 2 failed" in status and "RuntimeError: fake failure" in status


def test_a_trial_stopped_with_its_state_saved_is_interrupted_not_failed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = protocol_file(tmp_path, **{"final_gain = 0.9": "interrupt_at_step = 200"})
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out), "--workers", "2"]) == 1  # not finished: not ok
    printed = capsys.readouterr().out
    assert "2 done, 0 already done, 0 failed, 2 interrupted (rerun the same command to resume them)" in printed
    assert "interrupted fake_flat seed 0: training stopped at step 200" in printed
    record = json.loads((out / "fake_flat/seed-0/trial.json").read_text())
    assert record["status"] == "interrupted" and record["saved_state"]["step"] == 200
    assert "traceback" not in record
    assert store.trial_state(out / "fake_flat/seed-0").status == "interrupted"


def tensorboard_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the TensorBoard event files in ``folder``: tag -> [(step, value), ...]."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_tensorboard_logs_the_runners_evaluations(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("tensorboard")  # the tensorboard extra
    out = tmp_path / "out"
    stale = out / "fake_flat/seed-0/tensorboard/runner/events.out.tfevents.0.stale"  # of an earlier attempt
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"")
    path = protocol_file(tmp_path, re.sub(r"^seed = \d+$", "seed = 10000", FAKE, flags=re.M))  # evaluation seeds
    args = ["run", str(path), "--out", str(out), "--methods", "fake_flat", "--seeds", "0"]
    assert cli.main([*args, "--tensorboard"]) == 0
    assert not stale.exists()  # a trial begun afresh logs afresh
    rows = store.read_evals(out / "fake_flat/seed-0/evals.csv")
    scalars = tensorboard_scalars(out / "fake_flat/seed-0/tensorboard/runner")
    assert [step for step, _ in scalars["eval/success"]] == [100, 200, 300, 400]
    assert [value for _, value in scalars["eval/success"]] == pytest.approx([float(r["success"]) for r in rows])
    assert {"eval/success_stage", "eval/mean_return", "eval/delta", "eval/final_distance"} <= set(scalars)
    # Ray trials run in scratch folders that do not come back whole: refused, one line, exit 2
    capsys.readouterr()
    assert cli.main([*args, "--tensorboard", "--backend", "ray"]) == 2
    assert capsys.readouterr().err.strip() == (
        "tatd run: error: --tensorboard: local backend only (a Ray trial runs in a scratch folder on its node and "
        "sends back only its record, evaluations, policy and log)"
    )


@pytest.mark.parametrize(
    ("native", "fp32", "expected"),
    [
        (
            True,
            True,
            "2.22 CPU-hours (about 2.22 h on 1 cores), assuming 0.05 training env steps/s per trial on one "
            "core (measured with native bf16, as this CPU has)",
        ),
        (
            False,
            True,
            "0.00 CPU-hours (about 0.00 h on 1 cores), assuming 1000 training env steps/s per trial on one "
            "core (measured without native bf16, as on this CPU)",
        ),
        (
            False,
            False,
            "2.22 CPU-hours (about 2.22 h on 1 cores), assuming 0.05 training env steps/s per trial on one "
            "core (measured with native bf16, which this CPU lacks: expect several times slower)",
        ),
    ],
)
def test_the_estimate_takes_the_rate_measured_at_the_precision_this_cpu_trains_in(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    native: bool,
    fp32: bool,
    expected: str,
) -> None:
    """A CPU without native bf16 trains the update in fp32, several times slower: its own measured rate."""
    import methods.core

    monkeypatch.setattr(methods.core, "native_bf16", lambda: native)
    rates = "steps_per_second = 0.05" + ("\nsteps_per_second_fp32 = 1000.0" if fp32 else "")
    path = protocol_file(tmp_path, **{"steps_per_second = 1000.0": rates})
    args = [
        "run",
        str(path),
        "--out",
        str(tmp_path / "out"),
        "--methods",
        "fake_flat",
        "--seeds",
        "0",
        "--workers",
        "1",
        "--dry-run",
    ]
    assert cli.main(args) == 0
    assert f"estimated cost: 1 trials, {expected}" in capsys.readouterr().out
    # on Ray the trials run on the cluster's CPUs, whatever this one computes: the native rate, with a warning
    assert cli.main([*args, "--backend", "ray"]) == 0
    assert (
        "assuming 0.05 training env steps/s per trial on one core (measured with native bf16; a cluster CPU "
        "without it trains several times slower)"
    ) in capsys.readouterr().out


def test_a_local_run_far_beyond_the_machine_starts_only_with_yes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 400 steps at 0.05 steps/s (+ 0.4 s of evaluation): 2.2 h for the one trial, over the 2 h local limit
    path = protocol_file(tmp_path, **{"steps_per_second = 1000.0": "steps_per_second = 0.05"})
    out = tmp_path / "out"
    args = ["run", str(path), "--out", str(out), "--methods", "fake_flat", "--seeds", "0", "--workers", "1"]
    assert cli.main(args) == 2
    captured = capsys.readouterr()
    assert captured.err.strip() == (
        "tatd run: error: estimated 2.2 h on 1 local cores, beyond the 2 h a local run starts without asking: "
        "add --yes (make: YES=1) to start it here anyway, or run it on Ray as printed above"
    )
    ray = shlex.join(["tatd", "run", str(path), "--methods", "fake_flat", "--seeds", "0", "--backend", "ray"])
    assert "estimated cost: 1 trials, 2.22 CPU-hours (about 2.22 h on 1 cores)" in captured.out
    assert f"`ray start --head --num-cpus 1`, then `{ray} --address auto --out {shlex.quote(str(out))}`" in captured.out
    assert not out.exists()  # nothing started, nothing written
    assert cli.main([*args, "--dry-run"]) == 0  # an estimate alone needs no confirmation
    assert "--num-cpus 1" in capsys.readouterr().out and not out.exists()
    assert cli.main([*args, "--yes"]) == 0
    assert store.trial_state(out / "fake_flat/seed-0").status == "done"


def wait_for(predicate, timeout: float = 240.0) -> None:
    end = time.time() + timeout
    while not predicate():
        assert time.time() < end, "timed out"
        time.sleep(0.2)


def test_sigkill_of_a_trial_then_rerun_finishes_it_without_redoing_others(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    marker.mkdir()
    slow = f"[methods.fake_flat]\nmarker_dir = '{marker}'\nsleep_s = 1.0"
    path = protocol_file(
        tmp_path,
        **{"[methods.fake_flat]": slow, "[methods.fake_curriculum]\n": "", "seeds = [0, 1]": "seeds = [0, 1]"},
    )
    out = tmp_path / "out"
    runner = cli_process("run", str(path), "--out", str(out), "--workers", "1")
    victim = out / "fake_flat/seed-0"
    wait_for(lambda: len(store.read_evals(victim / "evals.csv")) >= 1)
    pid = json.loads((victim / "trial.json").read_text())["pid"]
    os.kill(pid, signal.SIGKILL)
    output, _ = runner.communicate(timeout=120)
    assert runner.returncode == 1, output
    assert "trial process killed by signal 9 (SIGKILL)" in output
    assert store.trial_state(out / "fake_flat/seed-1").status == "done"
    assert store.trial_state(victim).status == "failed"
    assert starts(marker) == ["fake_flat 0", "fake_flat 1"]
    rerun = cli_process("run", str(path), "--out", str(out), "--workers", "1")
    output, _ = rerun.communicate(timeout=120)
    assert rerun.returncode == 0, output
    assert "1 done, 1 already done, 0 failed" in output
    assert starts(marker) == ["fake_flat 0", "fake_flat 1", "fake_flat 0"]  # only the killed one again
    rows = store.read_evals(victim / "evals.csv")
    assert [int(r["step"]) for r in rows] == [100, 200, 300, 400]  # one clean attempt, nothing duplicated
    assert json.loads((victim / "trial.json").read_text())["attempt"] == 2


def test_a_second_sigterm_does_not_cut_the_trials_saving_their_state(tmp_path: Path) -> None:
    slow = "[methods.fake_flat]\nsleep_s = 0.5\nsave_s = 3.0"
    path = protocol_file(
        tmp_path, **{"[methods.fake_flat]": slow, "[methods.fake_curriculum]\n": "", "seeds = [0, 1]": "seeds = [0]"}
    )
    out = tmp_path / "out"
    runner = cli_process("run", str(path), "--out", str(out), "--workers", "1")
    trial = out / "fake_flat/seed-0"
    wait_for(lambda: len(store.read_evals(trial / "evals.csv")) >= 1)
    runner.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    runner.send_signal(signal.SIGTERM)  # while the trial saves (`timeout` and its parent both signalling)
    runner.communicate(timeout=120)
    record = json.loads((trial / "trial.json").read_text())
    assert record["status"] == "interrupted" and record["saved_state"]["step"] >= 100, record  # it got to save


def test_sigkill_of_the_runner_loses_no_finished_trial(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    marker.mkdir()
    slow = f"[methods.fake_flat]\nmarker_dir = '{marker}'\nsleep_s = 0.5"
    path = protocol_file(tmp_path, **{"[methods.fake_flat]": slow, "[methods.fake_curriculum]\n": ""})
    out = tmp_path / "out"
    runner = cli_process("run", str(path), "--out", str(out), "--workers", "1")
    wait_for(lambda: len(store.read_evals(out / "fake_flat/seed-1/evals.csv")) >= 1)
    runner.kill()
    runner.communicate(timeout=90)
    # the trial process dies with its runner (no orphan keeps training); the store says so
    wait_for(lambda: store.trial_state(out / "fake_flat/seed-1").status == "interrupted", timeout=90)
    assert store.trial_state(out / "fake_flat/seed-0").status == "done"
    rerun = cli_process("run", str(path), "--out", str(out), "--workers", "1")
    output, _ = rerun.communicate(timeout=120)
    assert rerun.returncode == 0, output
    assert starts(marker) == ["fake_flat 0", "fake_flat 1", "fake_flat 1"]


def test_a_saved_state_of_other_settings_is_not_overwritten(tmp_path: Path) -> None:
    from protocols.runner import ConflictError, pending

    trials = expand(
        load_protocol(protocol_file(tmp_path), registry_checker("fake_methods")), methods_module="fake_methods"
    )
    folder = tmp_path / "out" / trials[0].relpath
    (folder / "work" / "state").mkdir(parents=True)
    store.atomic_write_json(folder / "trial.json", {"id": "other", "status": "interrupted"})
    assert [t.id for t in pending(trials, tmp_path / "out")[0]] == [t.id for t in trials]  # no state: rerun
    (folder / "work" / "state" / "progress.pkl").write_bytes(pickle.dumps({"num_timesteps": 300, "elapsed_s": 1.0}))
    with pytest.raises(ConflictError, match="holds the saved training state of trial other"):
        pending(trials, tmp_path / "out")
    store.atomic_write_json(folder / "trial.json", {"id": trials[0].id, "status": "interrupted"})
    assert len(pending(trials, tmp_path / "out")[0]) == len(trials)  # its own state: resumed


def test_a_finished_trial_with_other_settings_is_not_overwritten(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    path = protocol_file(tmp_path, **{"[methods.fake_curriculum]\n": "", "seeds = [0, 1]": "seeds = [0]"})
    assert cli.main(["run", str(path), "--out", str(out)]) == 0
    before = (out / "fake_flat/seed-0/trial.json").read_text()
    path.write_text(path.read_text().replace("final_gain = 0.9", "final_gain = 0.8"))
    assert cli.main(["run", str(path), "--out", str(out)]) == 2
    assert "made with other settings" in capsys.readouterr().err
    assert (out / "fake_flat/seed-0/trial.json").read_text() == before


# --- Ray --------------------------------------------------------------------------------------------


def test_ray_backend_on_a_local_ray(tmp_path: Path) -> None:
    path = protocol_file(tmp_path, **{"final_gain = 0.9": "fail_at_step = 300"})
    protocol = load_protocol(path, registry_checker("fake_methods"))
    trials = expand(protocol, seeds=[0], methods_module="fake_methods")
    with local_ray(num_cpus=2):
        out = tmp_path / "out"
        summary = run(trials, RunOptions(out=out, backend="ray", methods_module="fake_methods"))
        # a trial whose worker process dies: failed, and so recorded, after it began
        dies = protocol_file(tmp_path, **{"final_gain = 0.9": "exit_at_step = 200", "[methods.fake_curriculum]\n": ""})
        lines = io.StringIO()
        dead = run(
            expand(load_protocol(dies, registry_checker("fake_methods")), seeds=[0], methods_module="fake_methods"),
            RunOptions(out=tmp_path / "dies", backend="ray", methods_module="fake_methods"),
            lines,
        )
    assert [t.method for t in summary.done] == ["fake_curriculum"]
    assert [t.method for t, _ in summary.failed.values()] == ["fake_flat"]
    done = json.loads((out / "fake_curriculum/seed-0/trial.json").read_text())
    assert done["status"] == "done" and done["id"] == trials[0].id
    assert len(store.read_evals(out / "fake_curriculum/seed-0/evals.csv")) == 4
    assert (out / "fake_curriculum/seed-0/policy.pt").exists()
    assert "step 400" in (out / "fake_curriculum/seed-0/train.log").read_text()
    failed = json.loads((out / "fake_flat/seed-0/trial.json").read_text())
    assert failed["status"] == "failed" and "fake failure at step 300" in failed["traceback"]
    assert [t.method for t, _ in dead.failed.values()] == ["fake_flat"]
    assert [line.split()[0] for line in lines.getvalue().splitlines()] == ["start", "failed"]
    record = json.loads((tmp_path / "dies/fake_flat/seed-0/trial.json").read_text())
    assert record["status"] == "failed" and record["error"].startswith("ray task failed:")
    assert store.trial_state(tmp_path / "dies/fake_flat/seed-0").status == "failed"


def test_a_sigtermed_ray_trial_keeps_its_state_in_a_store_its_node_shares(tmp_path: Path) -> None:
    import threading

    slow = {"final_gain = 0.9": "save_s = 0.1\nsleep_s = 0.5", "[methods.fake_curriculum]\n": ""}
    trials = expand(
        load_protocol(protocol_file(tmp_path, **slow), registry_checker("fake_methods")),
        seeds=[0],
        methods_module="fake_methods",
    )
    out = tmp_path / "out"
    folder = out / trials[0].relpath
    killed: list[int] = []

    def sigterm_once_training() -> None:  # after its first checkpoint: the trial's own handler is set
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            record = store.read_json(folder / "trial.json") or {}
            if record.get("status") == "running" and store.read_evals(folder / "evals.csv"):
                os.kill(int(record["pid"]), signal.SIGTERM)
                killed.append(int(record["pid"]))
            time.sleep(0.05)

    with local_ray(num_cpus=1):
        killer = threading.Thread(target=sigterm_once_training)
        killer.start()
        summary = run(trials, RunOptions(out=out, backend="ray", methods_module="fake_methods"))
        killer.join()
    assert killed and killed[0] != os.getpid()
    assert [t.method for t, _ in summary.interrupted.values()] == ["fake_flat"]
    record = json.loads((folder / "trial.json").read_text())
    assert record["status"] == "interrupted" and record["pid"] == killed[0]
    assert Path(record["saved_state"]["path"]).parent == (folder / "work").resolve()


def test_a_ray_task_runs_in_the_store_it_sees_and_in_scratch_where_it_does_not(tmp_path: Path) -> None:
    """Where a node shares the store, a trial runs in its store folder (its state saved there, so a rerun
    resumes it); elsewhere in scratch, its files sent back, a stopped one's lost state said in its record."""
    from protocols.ray_backend import LOST_STATE, _ray_trial, sees_store
    from protocols.runner import identity, make_job

    path = protocol_file(tmp_path, **{"final_gain = 0.9": "interrupt_at_step = 200"})
    trials = expand(load_protocol(path, registry_checker("fake_methods")), seeds=[0], methods_module="fake_methods")
    done, stopped = trials  # fake_curriculum finishes; fake_flat stops as a SIGTERM-ed resumable method does
    options = RunOptions(out=tmp_path / "out", methods_module="fake_methods")
    for trial in trials:
        store.mark_queued(options.out / trial.relpath, identity(trial))

    def task(trial: Trial, queue_id: str) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
        folder = options.out / trial.relpath
        queued = json.loads((folder / "trial.json").read_text())
        body = _ray_trial(make_job(trial, folder, options).to_json(), queue_id or queued["queue_id"])
        first = next(body)
        at_start = json.loads((folder / "trial.json").read_text())
        last = next(body)
        with pytest.raises(StopIteration):
            next(body)
        return first, at_start, last

    # in place: the task marks the trial running itself, and the store holds what the trial wrote
    first, at_start, last = task(done, "")
    assert first["in_place"] and last == {"in_place": True}
    assert at_start["status"] == "running" and at_start["pid"] == os.getpid() == first["pid"]
    folder = options.out / done.relpath
    assert json.loads((folder / "trial.json").read_text())["status"] == "done"
    assert len(store.read_evals(folder / "evals.csv")) == 4 and "step 400" in (folder / "train.log").read_text()
    first, _, _ = task(stopped, "")
    record = json.loads((options.out / stopped.relpath / "trial.json").read_text())
    assert record["status"] == "interrupted"
    assert Path(record["saved_state"]["path"]).parent == (options.out / stopped.relpath / "work").resolve()

    # another filesystem (a queue id this folder does not hold): scratch, and the store is not touched
    store.mark_queued(options.out / stopped.relpath, identity(stopped))
    before = (options.out / stopped.relpath / "trial.json").read_text()
    assert not sees_store(options.out / stopped.relpath, "another")
    first, at_start, last = task(stopped, "another")
    assert "in_place" not in first and at_start == json.loads(before)
    assert (options.out / stopped.relpath / "trial.json").read_text() == before
    sent = json.loads(last["files"]["trial.json"])
    assert sent["status"] == "interrupted" and "saved_state" not in sent and sent["error"].endswith(LOST_STATE)
    assert {"evals.csv", "train.log"} <= set(last["files"])


def test_a_queued_trial_keeps_its_last_attempt_and_is_interrupted_without_its_runner(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "fake_flat/seed-0"
    last = {"id": "old", "method": "fake_flat", "seed": 0, "status": "interrupted", "attempt": 2, "pid": 1}
    store.atomic_write_json(folder / "trial.json", last)
    new = {"id": "new", "method": "fake_flat", "seed": 0, "settings": {}}
    store.mark_queued(folder, new)
    state = store.trial_state(folder)
    assert state.status == "queued" and state.record["id"] == "new" and store.last_attempt(state.record) == last
    store.mark_queued(folder, new)  # a run stopped before the trial began, then another: still that attempt
    assert store.last_attempt(store.trial_state(folder).record) == last
    assert cli.main(["status", str(tmp_path)]) == 0
    assert "queued" in capsys.readouterr().out.splitlines()[-1]
    gone = subprocess.Popen(["true"])
    gone.wait()
    record = {**store.trial_state(folder).record, "runner": {"host": socket.gethostname(), "pid": gone.pid}}
    store.atomic_write_json(folder / "trial.json", record)
    assert store.trial_state(folder).status == "interrupted"
    # what a worker wrote is its own last attempt; nothing began: nothing
    assert store.last_attempt(last) == last and store.last_attempt({**new, "runner": {}}) == {}


class Snapshots(io.StringIO):
    """A progress stream that notes, with every line, what the store says of each trial at that moment."""

    def __init__(self, out: Path, trials: list[Trial]) -> None:
        super().__init__()
        self.out, self.trials = out, trials
        self.seen: list[tuple[str, dict[str, str], dict[str, Any]]] = []

    def write(self, text: str) -> int:
        if text.strip():
            states = {f"{t.method} {t.seed}": store.trial_state(self.out / t.relpath) for t in self.trials}
            self.seen.append((text, {k: s.status for k, s in states.items()}, {k: s.record for k, s in states.items()}))
        return super().write(text)


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_trial_is_queued_until_a_worker_begins_it(tmp_path: Path, backend: str) -> None:
    slow = "[methods.fake_flat]\nsleep_s = 0.5"  # 2 s running: the local runner looks every POLL_S
    path = protocol_file(
        tmp_path,
        **{"[methods.fake_flat]": slow, "[methods.fake_curriculum]\n": "", "seeds = [0, 1]": "seeds = [0, 1, 2]"},
    )
    trials = expand(load_protocol(path, registry_checker("fake_methods")), methods_module="fake_methods")
    out = tmp_path / "out"
    stream = Snapshots(out, trials)
    options = RunOptions(out=out, workers=1, backend=backend, methods_module="fake_methods")
    if backend == "ray":
        with local_ray(num_cpus=1):  # one trial at a time, as --workers 1 locally
            summary = run(trials, options, stream)
    else:
        summary = run(trials, options, stream)
    assert summary.ok and len(summary.done) == 3
    began: list[str] = []
    ended: list[str] = []
    for line, states, records in stream.seen:
        word, method, _, seed = line.split()[:4]
        if word == "start":
            began.append(f"{method} {seed}")
            # the record of the worker that began it, not one the runner wrote
            assert (
                records[began[-1]].get("pid")
                == json.loads((out / f"{method}/seed-{seed}/trial.json").read_text())["pid"]
            )
        elif word == "done":
            ended.append(f"{method} {seed}")
        else:
            continue  # a checkpoint (the local runner may read a trial's last one after it ended)
        # at every start and end: what has not begun is queued, what began runs until it is done
        assert states == {k: "done" if k in ended else "running" if k in began else "queued" for k in states}, line
    assert [line.split()[0] for line, _, _ in stream.seen if not line.startswith(" ")] == ["start", "done"] * 3
    assert sorted(began) == sorted(ended) == ["fake_flat 0", "fake_flat 1", "fake_flat 2"]
    pids = {json.loads((out / t.relpath / "trial.json").read_text())["pid"] for t in trials}
    # a process per trial locally; a Ray worker process runs one trial after another (imports paid once)
    assert len(pids) == 3 if backend == "local" else len(pids) < 3


def test_progress_bars_on_a_terminal_and_lines_elsewhere(tmp_path: Path) -> None:
    from protocols.progress import Progress

    protocol = load_protocol(FIXTURES / "fake.toml", registry_checker("fake_methods"))
    a, b, c = expand(protocol, methods_module="fake_methods")[:3]

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    screen = Terminal()
    bars = Progress(total=4, initial=1, stream=screen)
    bars.started(a)
    bars.started(b)
    bars.checkpoint(a, 200, 0.25)
    bars.finished(a, "done")
    bars.started(c)  # takes the free slot
    assert sorted(abs(bar.pos) for bar in bars._bars.values()) == [1, 2]
    bars.close()
    text = screen.getvalue()
    assert "protocol" in text and "fake_curriculum s0" in text and "success 0.25" in text
    plain = io.StringIO()
    lines = Progress(total=4, initial=0, stream=plain)
    lines.started(a)
    lines.checkpoint(a, 200, 0.25)
    lines.checkpoint(a, 200, 0.25)  # unchanged: not repeated
    lines.finished(a, "done")
    assert plain.getvalue().splitlines() == [
        f"start fake_curriculum seed 0 ({a.id})",
        "  fake_curriculum seed 0: step 200/400 success 0.25",
        "done fake_curriculum seed 0 [1/4]",
    ]


# --- the smoke protocol with the real methods (what CI runs) -----------------------------------------


def test_a_trial_after_others_in_one_process_is_the_trial_in_a_fresh_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What lets a Ray worker process run one trial after another (no ``max_calls=1``)."""
    from protocols.worker import Job, run_trial

    monkeypatch.delenv("TATD_METHODS_MODULE")
    trials = {t.method: t for t in expand(load_protocol("smoke"), methods=["ppo", "ddpg"])}

    def scores(folder: Path) -> list[dict[str, str]]:
        timings = ("wall_time_s", "eval_time_s")
        return [{k: v for k, v in r.items() if k not in timings} for r in store.read_evals(folder / "evals.csv")]

    fresh = subprocess.run(  # as the local backend runs it
        [sys.executable, "-m", "protocols.worker"],
        input=json.dumps(Job(trials["ddpg"], str(tmp_path / "fresh")).to_json()),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert fresh.returncode == 0, fresh.stdout + fresh.stderr
    for name in ("ppo", "ddpg"):  # in this process, after whatever tests ran here before
        assert run_trial(Job(trials[name], str(tmp_path / name))) == "done"
    assert scores(tmp_path / "ddpg") == scores(tmp_path / "fresh") and len(scores(tmp_path / "fresh")) == 3
    assert any(r["critic_loss"] for r in scores(tmp_path / "ddpg"))  # training statistics are compared too


def test_tensorboard_of_a_real_her_trial_has_its_losses_and_the_runners_success(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("tensorboard")
    monkeypatch.delenv("TATD_METHODS_MODULE")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    # the smoke size with a fourth episode: SB3's logger writes every 4 episodes
    smoke = Path(load_protocol("smoke").path).read_text()
    path = protocol_file(tmp_path, smoke, **{"total_steps = 450": "total_steps = 600", "T = 150 }": "T = 300 }"})
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--methods", "her", "--out", str(out), "--workers", "1", "--tensorboard"]) == 0
    board = out / "her/seed-0/tensorboard"
    assert sorted(p.name for p in board.iterdir()) == ["DDPG_1", "runner"]
    assert {"train/critic_loss", "train/actor_loss"} <= set(tensorboard_scalars(board / "DDPG_1"))  # SB3's own
    runner = tensorboard_scalars(board / "runner")
    assert [step for step, _ in runner["eval/success"]] == [150, 300, 450, 600]
    assert [step for step, _ in runner["train/critic_loss"]] == [300, 450, 600]  # the last losses, once trained


def test_smoke_protocol_end_to_end_with_the_real_methods(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import methods

    monkeypatch.delenv("TATD_METHODS_MODULE")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    monkeypatch.setenv("PYOPENGL_PLATFORM", os.environ.get("PYOPENGL_PLATFORM", "egl"))
    out = tmp_path / "smoke"
    started = time.time()
    runner = cli_process("run", "smoke", "--workers", "2", "--out", str(out))
    output, _ = runner.communicate(timeout=600)
    assert runner.returncode == 0, output
    assert "10 done, 0 already done, 0 failed" in output
    states = store.scan(out)
    assert sorted(s.method for s in states) == sorted(methods.REGISTRY)
    assert all(s.status == "done" and s.last_step >= 450 for s in states)
    rows = store.read_evals(out / "tatd_her/seed-0/evals.csv")
    assert list(rows[0]) == list(store.EVALS_HEADER)
    assert all(0.0 <= float(r["moved_cube2"]) <= 1.0 and float(r["dist_cube1_stage"]) > 0 for r in rows)
    assert any(r["critic_loss"] != "" for r in rows) and any(r["train_success"] != "" for r in rows)
    report = cli_process("report", str(out), "--reps", "200")
    output, _ = report.communicate(timeout=600)  # a hang guard, as the run's: 300 s failed on a saturated machine
    assert report.returncode == 0, output
    text = (out / "report.html").read_text()
    assert text.count("<img alt=") >= 3 and "SHORT BUDGET" in text
    for name in methods.REGISTRY:
        assert f"<td>{name}</td>" in text
    print(f"smoke run and report: {time.time() - started:.0f} s")


def test_the_estimate_counts_the_steps_left_of_a_begun_trial_and_no_fewer_hours_than_the_longest() -> None:
    from protocols import cost
    from protocols.spec import load_protocol
    from protocols.trials import expand

    first, second = expand(load_protocol("smoke"))[:2]
    fresh = cost.estimate([first, second], 0.1)
    begun = cost.estimate([first, second], 0.1, begun={first.id: first.total_steps - 150})
    assert (begun.begun, begun.begun_left, begun.begun_total) == (1, 150, first.total_steps)
    assert begun.train_steps == fresh.train_steps - first.total_steps + 150
    alone = cost.estimate([second], 0.1)
    # two cores cannot finish sooner than the fresh trial alone takes, however little the other has left
    assert begun.wall_hours(2) == pytest.approx(alone.cpu_hours) and begun.wall_hours(2) > begun.cpu_hours / 2
    assert "1 of them go on from a saved state, with 150 of their" in begun.line(2) and "saved" not in fresh.line(2)


def test_the_estimate_evaluates_at_each_tasks_episode_length_and_on_the_stage_while_a_curriculum_trains_one() -> None:
    from protocols import cost
    from protocols.spec import load_protocol
    from protocols.trials import expand

    trials = {t.method: t for t in expand(load_protocol("smoke"), seeds=[0])}
    her, tatd, no_ta = trials["her"], trials["tatd_her"], trials["tatd_her_no_ta"]
    once = her.eval_episodes * 150  # one checkpoint's episodes on the two-cube task
    assert cost.eval_steps(her) == math.ceil(her.total_steps / her.eval_interval) * once
    assert cost.eval_steps(no_ta) == math.ceil(no_ta.total_steps / no_ta.eval_interval) * once  # T only: its task
    # A1 and A2 (150 steps each of smoke's 450) are scored on T and on the stage, T once
    assert tatd.stage_steps == {"A1": 150, "A2": 150, "T": 150} and tatd.eval_interval == 150
    assert cost.eval_steps(tatd) == (3 + 2) * once
    assert cost.eval_steps(tatd, begun=300) == 1 * once  # gone on from a state in T
    assert cost.eval_steps(tatd, begun=150) == (2 + 1) * once
    # HER on A2 trains A2 alone, which is its evaluation task: once (its configured stages are T's)
    on_a2 = expand(load_protocol("a2_compare"), seeds=[0])[0]
    assert cost.eval_steps(on_a2) == math.ceil(on_a2.total_steps / on_a2.eval_interval) * on_a2.eval_episodes * 150
    pnp = expand(load_protocol("pnp_grip"), seeds=[0])[0]
    assert cost.eval_steps(pnp, begun=pnp.total_steps - 3 * pnp.eval_interval) == 3 * pnp.eval_episodes * 50
