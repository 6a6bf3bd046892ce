"""A run stopped by SIGTERM saves its state and resumes where it stopped: through the method, through
the runner's trial worker, and ``tatd train`` (a one-trial run of that runner)."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import socket
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
import pytest

import methods
from methods import state
from methods.base import Budget, TrainingInterrupted
from methods.callbacks import TrainingCallbacks
from methods.her_family import HerFamilyMethod
from methods.network import FixedMeanStd, NormalizedGoalExtractor
from protocols import cli, store
from protocols.evaluation import CheckpointEvaluator

TINY = {"n_envs": 2, "episodes_per_env": 1, "gradient_steps": 2, "batch_per_env": 16, "buffer_size": 2_000}
"""Two sub-envs (the buffer's env axis is saved too), one 150-step episode each per 300-step cycle."""
BUDGET = Budget(1200, 300, {"A1": 600, "A2": 300, "T": 300})


def make_her(name: str, overrides: Mapping[str, Any]) -> HerFamilyMethod:
    """``methods.make_method`` for the HER family's methods, typed as such (their ``build``, ``model``)."""
    return cast(HerFamilyMethod, methods.make_method(name, overrides))


def sigterm_at(n: int, calls: list[int]) -> Callable[[int, Any, Any], None]:
    """An ``on_checkpoint`` that records steps and sends this process SIGTERM at its ``n``-th call."""

    def on_checkpoint(step: int, policy: Any, extras: Any) -> None:
        calls.append(step)
        if len(calls) == n:
            os.kill(os.getpid(), signal.SIGTERM)

    return on_checkpoint


def params(model: Any) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}


def test_a_stopped_run_saves_everything_and_resumes_where_it_stopped(tmp_path: Path) -> None:
    work = tmp_path / "work"
    first = make_her("tatd_her", TINY)
    calls: list[int] = []
    with pytest.raises(TrainingInterrupted) as stop:
        first.train("T", BUDGET, 0, on_checkpoint=sigterm_at(2, calls), workdir=work)
    assert calls == [300, 600] and stop.value.step == 600  # stopped at the next cycle start, step taken back
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone again
    saved = state.saved_progress(work)
    assert saved is not None and saved["step"] == 600 and saved["elapsed_s"] > 0

    # the saved state, loaded into a fresh build, is the stopped run's state
    fresh = make_her("tatd_her", TINY)
    model, curriculum = fresh.build("T", BUDGET, 0, work)
    callback = TrainingCallbacks(BUDGET.eval_interval, None, curriculum, task="T")
    state.load(model, callback, work)
    assert model.env is not None and None not in model.env.get_attr("_replay")  # its episodes, to draw again
    old = first.model
    assert all(np.array_equal(v, params(old)[k]) for k, v in params(model).items())
    adam, old_adam = model.actor.optimizer.state_dict()["state"], old.actor.optimizer.state_dict()["state"]
    assert adam[0]["step"] == old_adam[0]["step"] > 0
    buf, old_buf = model.replay_buffer, old.replay_buffer
    assert buf.pos == old_buf.pos == 300 and buf.valid_indices().tolist() == old_buf.valid_indices().tolist()
    np.testing.assert_array_equal(buf.observations["observation"][:300], old_buf.observations["observation"][:300])
    np.testing.assert_array_equal(model.normalizer.obs.sum, old.normalizer.obs.sum)
    assert (model.num_timesteps, model._n_updates, model._episode_num) == (600, old._n_updates, old._episode_num)
    assert curriculum is not None and curriculum.stage.task == "A2" and curriculum.stage_start == 600
    assert model.env is not None
    assert model.env.get_attr("task") == ["A2", "A2"] and callback.checkpoints.next_eval == 900
    assert [h["step"] for h in callback.history] == [300, 600] and len(callback.diagnostics.moved_cube2) == 4

    # a state saved before the callbacks were split (one dict of the one callback's attributes) loads alike
    old_format = tmp_path / "old"
    shutil.copytree(work, old_format)
    pkl = state.state_dir(old_format) / "progress.pkl"
    progress = pickle.loads(pkl.read_bytes())
    parts = progress.pop("callbacks")
    progress["callback"] = {**parts["checkpoints"], **parts["diagnostics"]}
    del progress["episodes"], progress["episode_draws"]  # kept since 2026-12-25: before, fresh episodes
    pkl.write_bytes(pickle.dumps(progress))
    model_b, curriculum_b = make_her("tatd_her", TINY).build("T", BUDGET, 0, old_format)
    callback_b = TrainingCallbacks(BUDGET.eval_interval, None, curriculum_b, task="T")
    state.load(model_b, callback_b, old_format)
    assert callback_b.state() == callback.state() and callback_b.stage == "A2"
    assert model_b.env is not None and model_b.env.get_attr("_replay") == [None, None]  # nothing to replay

    # resuming twice from the same state gives the same run; it goes on with A2, then T, and cleans up
    copy = tmp_path / "copy"
    shutil.copytree(work, copy)
    runs = []
    for folder in (work, copy):
        method = make_her("tatd_her", TINY)
        seen: list[tuple[int, str]] = []
        method.train(
            "T",
            BUDGET,
            0,
            on_checkpoint=lambda s, p, e, seen=seen: seen.append((s, e["stage"])),  # type: ignore[misc]
            workdir=folder,
        )
        runs.append(method)
        assert seen == [(900, "A2"), (1200, "T")]
        assert state.saved_progress(folder) is None
        assert [h["step"] for h in method.history] == [300, 600, 900, 1200]  # the history goes on too
    assert all(np.array_equal(v, params(runs[1].model)[k]) for k, v in params(runs[0].model).items())
    assert runs[0].model.num_timesteps == 1200


def test_a_run_starts_from_another_runs_saved_state(tmp_path: Path) -> None:
    work = tmp_path / "a1"
    a1 = make_her("tatd_her", {**TINY, "stages": ("A1",)})
    with pytest.raises(TrainingInterrupted):  # an A1 run stopped after two cycles keeps its state
        a1.train("A1", Budget(1200, 300), 0, on_checkpoint=sigterm_at(2, []), workdir=work)
    a2_settings = {**TINY, "stages": ("A2",), "init_from": str(work / state.STATE), "actor_lr": 5e-4}

    # the networks, optimisers, normaliser and buffer are the A1 run's; counters and learning rates are new
    model, _ = make_her("tatd_her", a2_settings).build("A2", Budget(600, 300), 1, None)
    state.warm_start(model, work)  # the folder holding state/ works too
    assert all(np.array_equal(v, params(a1.model)[k]) for k, v in params(model).items())
    assert model.critic.optimizer.state_dict()["state"][0]["step"] > 0
    assert [g["lr"] for g in model.actor.optimizer.param_groups] == [5e-4] != [a1.model.actor_lr]
    assert model.replay_buffer.pos == 300 and model.num_timesteps == 0 and model._n_updates == 0
    np.testing.assert_array_equal(model.normalizer.obs.sum, a1.model.normalizer.obs.sum)

    # it trains its own budget on A2 with its own checkpoints, and stops and resumes as any run does
    a2_work = tmp_path / "a2"
    seen: list[Any] = []
    with pytest.raises(TrainingInterrupted):
        make_her("tatd_her", a2_settings).train(
            "A2", Budget(600, 300), 1, on_checkpoint=sigterm_at(1, seen), workdir=a2_work
        )
    # its state records where it came from, with the command of the run that saved the source, so a
    # chain of warm starts (A1 -> A2 -> a variant) stays traceable from its last run
    (a2_work / "run.json").write_text(json.dumps({"command": "tatd train tatd_her --task A2", "commit": "abc"}))
    chain = state.lineage(a2_work)
    assert [(e["state"], e["step"]) for e in chain] == [
        (str((work / state.STATE).resolve()), 600),
        (str(state.state_dir(a2_work).resolve()), 300),
    ]
    assert "command" not in chain[0] and chain[1]["command"] == "tatd train tatd_her --task A2"
    variant, _ = make_her("tatd_her", a2_settings).build("A2", Budget(600, 300), 2, None)
    state.warm_start(variant, a2_work)
    assert variant.lineage == chain
    a2 = make_her("tatd_her", a2_settings)
    a2.train("A2", Budget(600, 300), 1, on_checkpoint=lambda s, p, e: seen.append((s, e["stage"])), workdir=a2_work)
    assert seen == [300, (600, "A2")] and a2.model.replay_buffer.pos == 300 + 600 // 2
    assert a2.model.env is not None
    assert a2.model.env.get_attr("task") == ["A2", "A2"]
    assert any(not np.array_equal(v, params(a1.model)[k]) for k, v in params(a2.model).items())  # it trained

    with pytest.raises(FileNotFoundError, match="no saved training state in"):
        state.warm_start(model, tmp_path)
    small = make_her("tatd_her", {**a2_settings, "buffer_size": 100}).build("A2", Budget(600, 300), 1, None)
    with pytest.raises(ValueError, match="does not fit this run: saved buffer has 300 rows"):
        state.warm_start(small[0], work)


def test_a_twin_critic_run_starts_from_a_one_critic_state_with_its_second_critic_as_built(tmp_path: Path) -> None:
    work = tmp_path / "a1"
    a1 = make_her("tatd_her", {**TINY, "stages": ("A1",)})
    with pytest.raises(TrainingInterrupted):
        a1.train("A1", Budget(1200, 300), 0, on_checkpoint=sigterm_at(2, []), workdir=work)
    twin = {**TINY, "stages": ("A2",), "twin_critics": True}
    model, _ = make_her("tatd_her", twin).build("A2", Budget(600, 300), 1, None)
    built = params(model)
    state.warm_start(model, work)
    loaded, saved = params(model), params(a1.model)
    for key, value in loaded.items():  # the saved critic is the first; the added one and its target as built
        if ".qf1." in key:
            np.testing.assert_array_equal(value, built[key])
        else:
            np.testing.assert_array_equal(value, saved[key])
    assert any(".qf1." in key for key in loaded)
    moments = model.critic.optimizer.state_dict()["state"]
    first = len(list(model.critic.q_networks[0].parameters()))
    assert sorted(moments) == list(range(first)) and all(m["step"] > 0 for m in moments.values())
    saved_moments = a1.model.critic.optimizer.state_dict()["state"]
    for i in range(first):  # the first critic's Adam moments are the saved critic's
        for name in ("exp_avg", "exp_avg_sq"):
            np.testing.assert_array_equal(moments[i][name].numpy(), saved_moments[i][name].numpy())
    model.learn(300)  # and it trains: the added critic's moments start there
    assert len(model.critic.optimizer.state_dict()["state"]) == 2 * first

    # a resume is exact: a twin run's own state holds both critics; a one-critic run cannot take a twin state
    twin_work = tmp_path / "twin"
    with pytest.raises(TrainingInterrupted):
        make_her("tatd_her", twin).train("A2", Budget(1200, 300), 0, on_checkpoint=sigterm_at(1, []), workdir=twin_work)
    single, _ = make_her("tatd_her", {**TINY, "stages": ("A2",)}).build("A2", Budget(600, 300), 1, None)
    with pytest.raises(ValueError, match="does not fit this run"):
        state.warm_start(single, twin_work)


def test_a_warm_start_keeps_the_goal_statistics_the_run_fixes_itself(tmp_path: Path) -> None:
    work = tmp_path / "a1"
    a1 = make_her("tatd_her", {**TINY, "stages": ("A1",)})
    with pytest.raises(TrainingInterrupted):
        a1.train("A1", Budget(1200, 300), 0, on_checkpoint=sigterm_at(1, []), workdir=work)
    running = a1.model.normalizer.goal
    assert running.count > 0 and not isinstance(running, FixedMeanStd)

    # running statistics -> workspace ones: the loaded observation statistics, the run's own goal ones
    fixed = {**TINY, "stages": ("A2", "T"), "goal_norm": "workspace"}
    model, _ = make_her("tatd_her", fixed).build("T", Budget(600, 300), 1, None)
    workspace = model.normalizer.goal
    state.warm_start(model, work)
    assert model.normalizer.goal is workspace and isinstance(workspace, FixedMeanStd)
    np.testing.assert_array_equal(model.normalizer.obs.sum, a1.model.normalizer.obs.sum)
    extractor = cast(NormalizedGoalExtractor, model.policy.actor.features_extractor)
    assert np.allclose(extractor.goal_std.numpy(), workspace.std)  # what the networks normalise by
    assert not np.allclose(workspace.std, running.std)

    # and a run whose statistics go on running cannot start from fixed ones (they never counted anything)
    fixed_work = tmp_path / "fixed"
    with pytest.raises(TrainingInterrupted):
        make_her("tatd_her", {**fixed, "stages": ("A1",)}).train(
            "A1", Budget(1200, 300), 0, on_checkpoint=sigterm_at(1, []), workdir=fixed_work
        )
    model, _ = make_her("tatd_her", {**TINY, "stages": ("A2",)}).build("A2", Budget(600, 300), 1, None)
    with pytest.raises(ValueError, match="has fixed goal statistics"):
        state.warm_start(model, fixed_work)
    # nor does a run resume with other goal statistics than it saved
    with pytest.raises(ValueError, match="goal statistics are running, this run's fixed"):
        make_her("tatd_her", {**fixed, "stages": ("A1",)}).train("A1", Budget(1200, 300), 0, workdir=work)

    # `tatd probe goals` says how T's air targets reach the networks under each state's statistics
    out = tmp_path / "goals.csv"
    assert cli.main(["probe", "goals", str(work), str(fixed_work / state.STATE), "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert list(table["goal_statistics"]) == ["RunningMeanStd", "FixedMeanStd"] and list(table["step"]) == [300, 300]
    assert table["goal2_z_std"][0] == pytest.approx(0.01) and table["share_clipped"][0] > 0.9  # the floor: squashed
    assert table["share_clipped"][1] == 0.0 and table["normalised_max"][1] < 5
    assert cli.main(["probe", "goals", str(tmp_path / "none"), "--out", str(tmp_path / "x.csv")]) == 2
    assert cli.main(["probe", "goals", str(tmp_path), "--out", str(tmp_path / "x.csv")]) == 2  # no state in it
    assert not (tmp_path / "x.csv").exists()


def test_stage_snapshots_keep_the_state_at_each_stage_end_to_start_other_runs_from(tmp_path: Path) -> None:
    work, settings = tmp_path / "run", {**TINY, "stages": ("A1", "A2"), "stage_snapshots": True}
    budget = Budget(900, 300, {"A1": 600, "A2": 300})
    make_her("tatd_her", settings).train("A2", budget, 0, workdir=work)
    snapshots = work / state.SNAPSHOTS
    assert sorted(p.name for p in snapshots.iterdir()) == ["A1", "A2"]
    steps = {task: (state.saved_progress(snapshots / task) or {}).get("step") for task in ("A1", "A2")}
    assert steps == {"A1": 600, "A2": 900}  # at the switch, after A1's last updates; at the budget's end
    assert state.saved_progress(work) is None  # the run's own state goes at the budget's end, as before

    (work / "run.json").write_text(json.dumps({"command": "tatd train tatd_her --task A2 --out run"}))
    model, _ = make_her("tatd_her", {**TINY, "stages": ("A2",)}).build("A2", Budget(300, 300), 1, None)
    state.warm_start(model, snapshots / "A1")  # A2 variants start from A1's end without rerunning A1
    assert model.replay_buffer.pos == 600 // 2 and model.lineage[-1]["step"] == 600
    assert model.lineage[-1]["command"] == "tatd train tatd_her --task A2 --out run"
    with pytest.raises(ValueError, match="stage_snapshots needs a workdir"):
        make_her("tatd_her", settings).train("A2", budget, 0)


def test_tatd_train_resumes_its_trial_and_a_warm_start_names_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`tatd train` is a one-trial protocol run: a trial of its settings stopped with its state saved is
    resumed by the same command, and a run warm-started from a saved state records where it came from."""
    from protocols.cli import build_parser, main
    from protocols.spec import parse_protocol
    from protocols.train_cli import train_protocol
    from protocols.trials import expand
    from protocols.worker import WORK, Job, run_trial

    tiny = [f"--set={k}={v}" for k, v in TINY.items()]
    args = ["train", "her", "--task", "A1", *tiny, "--steps", "1200", "--eval-interval", "300", "--eval-episodes", "2"]
    args += ["--out", str(tmp_path)]
    (trial,) = expand(parse_protocol(train_protocol(build_parser().parse_args(args)), "tatd train her"))
    folder = tmp_path / trial.relpath
    score, calls = CheckpointEvaluator.__call__, []

    def sigterm_at_the_second(self, policy, stage, training_delta=None):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # as `timeout` does at the end of its time box
        return score(self, policy, stage, training_delta)

    monkeypatch.setattr(CheckpointEvaluator, "__call__", sigterm_at_the_second)
    stopped = Job(trial=trial, folder=str(folder), provenance={"command": "tatd train her (stopped)"})
    assert run_trial(stopped) == "interrupted"
    monkeypatch.setattr(CheckpointEvaluator, "__call__", score)
    assert [r["step"] for r in store.read_evals(folder / store.EVALS_FILE)] == ["300", "600"]

    # a run warm-started from the stopped one names it in its trial.json: path, step, the source's command
    warm = [*args[:-1], str(tmp_path / "warm"), "--steps", "300", "--set", f"init_from={folder / WORK}"]
    assert main(warm) == 0
    (source,) = json.loads((tmp_path / "warm" / trial.relpath / store.TRIAL_FILE).read_text())["warm_start"]
    assert source["step"] == 600 and source["command"] == "tatd train her (stopped)"
    capsys.readouterr()
    assert main([*warm[:-1], f"init_from={tmp_path / 'none'}", "--out", str(tmp_path / "cold")]) == 2
    assert "init_from: no saved training state in" in capsys.readouterr().err  # one line, nothing written
    assert not (tmp_path / "cold").exists()

    before = {f: (folder / f).read_bytes() for f in (store.TRIAL_FILE, store.EVALS_FILE)}
    with store.trial_locks(tmp_path, [trial.relpath]):  # a run still writing it: a second run is refused, untouched
        assert main(args) == 2
    assert f"pid: {socket.gethostname()} {os.getpid()}) is writing the trials left to run here (1)" in (
        capsys.readouterr().err
    )
    assert {f: (folder / f).read_bytes() for f in before} == before

    assert main(args) == 0  # the same command resumes it
    record = json.loads((folder / store.TRIAL_FILE).read_text())
    assert record["status"] == "done" and record["attempt"] == 2 and record["resumed_at_step"] == 600
    assert [int(r["step"]) for r in store.read_evals(folder / store.EVALS_FILE)] == [300, 600, 900, 1200]
    assert state.saved_progress(folder / WORK) is None and (folder / record["policy_file"]).exists()


def test_the_runner_resumes_a_stopped_trial_from_its_state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from protocols import store
    from protocols.spec import load_protocol
    from protocols.trials import expand
    from protocols.worker import WORK, Job, run_trial

    trial = next(t for t in expand(load_protocol("smoke")) if t.method == "tatd_her")
    job = Job(trial=trial, folder=str(tmp_path))
    score, calls = CheckpointEvaluator.__call__, []

    def sigterm_at_the_second(self, policy, stage, training_delta=None):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return score(self, policy, stage, training_delta)

    monkeypatch.setattr(CheckpointEvaluator, "__call__", sigterm_at_the_second)
    assert run_trial(job) == "interrupted"  # not failed: its state is saved for the next attempt
    record = store.read_json(tmp_path / store.TRIAL_FILE) or {}
    saved = state.saved_progress(tmp_path / WORK)
    assert saved is not None and record["saved_state"]["step"] == saved["step"] and "traceback" not in record
    assert store.trial_state(tmp_path).status == "interrupted"
    monkeypatch.setattr(CheckpointEvaluator, "__call__", score)

    assert run_trial(job) == "done"
    record = store.read_json(tmp_path / store.TRIAL_FILE) or {}
    rows = store.read_evals(tmp_path / store.EVALS_FILE)
    assert [int(r["step"]) for r in rows] == [150, 300, 450] and [r["stage"] for r in rows] == ["A1", "A2", "T"]
    assert record["attempt"] == 2 and record["resumed_at_step"] == 300
    assert record["wall_time_s"] >= float(rows[1]["wall_time_s"])
    assert state.saved_progress(tmp_path / WORK) is None


def test_sigterm_to_the_runner_stops_its_trials_with_their_state_and_the_rerun_resumes(tmp_path: Path) -> None:
    import subprocess
    import sys
    import time

    from protocols import store

    protocol = (Path("protocols") / "smoke.toml").read_text()
    old = "total_steps = 450\nstage_steps = { A1 = 150, A2 = 150, T = 150 }"
    assert old in protocol
    path = tmp_path / "long.toml"
    # long enough that the SIGTERM after the first checkpoint (600) comes well before the end; the rerun
    # trains the rest (at 30000 steps this was the suite's slowest test: 524 s beside two trainings)
    longer = protocol.replace(old, "total_steps = 6000\nstage_steps = { A1 = 2000, A2 = 2000, T = 2000 }")
    assert "interval = 150\n" in longer
    path.write_text(longer.replace("interval = 150\n", "interval = 600\n"))
    out = tmp_path / "out"
    command = [sys.executable, "-m", "protocols.cli", "run", str(path), "--methods", "tatd_her", "--out", str(out)]
    env = {**os.environ, "TATD_METHODS_MODULE": "methods"}
    runner = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    evals = out / "tatd_her" / "seed-0" / store.EVALS_FILE
    deadline = time.time() + 300
    while not store.read_evals(evals) and time.time() < deadline and runner.poll() is None:
        time.sleep(0.1)
    assert store.read_evals(evals), "no first checkpoint"
    runner.send_signal(signal.SIGTERM)  # as a scheduler preempting the job does
    output, _ = runner.communicate(timeout=300)
    assert runner.returncode == 130, output
    folder = evals.parent
    saved = state.saved_progress(folder / "work")
    assert saved is not None and 600 <= saved["step"] < 6000, output  # stopped between the checkpoint and the end
    record = json.loads((folder / store.TRIAL_FILE).read_text())
    assert record["status"] == "interrupted" and record["saved_state"]["step"] == saved["step"], record

    rerun = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600, check=False)  # the same
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    left = f"1 of them go on from a saved state, with {6000 - saved['step']:,} of their 6,000 training steps left"
    assert left in rerun.stdout  # the estimate counts what is left of a resumed trial
    record = json.loads((folder / store.TRIAL_FILE).read_text())
    assert record["status"] == "done" and record["resumed_at_step"] == saved["step"] and record["attempt"] == 2
    steps = [int(r["step"]) for r in store.read_evals(evals)]
    assert steps == sorted(set(steps)) and steps[-1] == 6000


def _t_arm_snapshot(tmp_path: Path) -> tuple[Path, Path, Any]:
    """A tiny TATD-HER run on T alone with stage snapshots, and a protocol whose method ``arm`` it is: the
    protocol, T's snapshot (taken where the run ends) and the run's policy."""
    settings = {**TINY, "stages": ("T",), "stage_snapshots": True}
    work = tmp_path / "run"
    trained = make_her("tatd_her", settings).train("T", Budget(600, 300), 0, workdir=work)
    arm = "\n".join(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in settings.items())
    protocol = tmp_path / "p.toml"
    protocol.write_text(
        'name = "p"\ntask = "T"\nseeds = [0]\n[budget]\ntotal_steps = 600\n[eval]\ninterval = 300\n'
        f'[methods.arm]\nmethod = "tatd_her"\n{arm}\n'
    )
    return protocol, work / state.SNAPSHOTS / "T", trained


def test_probe_rewards_recomputes_an_arm_s_sampled_rewards_at_each_delta_on_a_saved_buffer(tmp_path: Path) -> None:
    """`tatd probe rewards`: the arm's sampler on a saved T state's buffer. At a delta of 1 m every sample is
    rewarded, air goals (T's real ones) and table ones alike; at 0.5 cm fewer are; a wrong arm writes nothing."""
    from protocols import probes

    protocol, state_dir, _ = _t_arm_snapshot(tmp_path)
    table = probes.rewarded(protocol, "arm", [state_dir], deltas=(1.0, 0.005), batches=2, batch_size=64)
    loose, tight = table.iloc[0], table.iloc[1]
    assert loose["air_goal_share"] > 0.2 and loose["air_goals_rewarded"] == loose["table_goals_rewarded"] == 1.0
    assert tight["air_goals_rewarded"] < 1.0 and tight["samples"] == 128
    # the sampler draws for the protocol's task, not a curriculum arm's first stage (A1: cube 1 alone counts)
    staged = tmp_path / "staged.toml"
    staged.write_text(protocol.read_text().replace('stages = ["T"]', 'stages = ["A1", "T"]'))
    again = probes.rewarded(staged, "arm", [state_dir], deltas=(1.0, 0.005), batches=2, batch_size=64)
    pd.testing.assert_frame_equal(again, table)
    on_a1 = probes.rewarded(staged, "arm", [state_dir], deltas=(0.005,), batches=2, batch_size=64, task="A1")
    assert on_a1["task"].tolist() == ["A1"] and table["task"].tolist() == ["T", "T"]
    assert on_a1.iloc[0]["table_goals_rewarded"] != tight["table_goals_rewarded"]
    out = tmp_path / "rewards.csv"
    assert cli.main(["probe", "rewards", str(protocol), "nope", str(state_dir), "--out", str(out)]) == 2
    assert cli.main(["probe", "rewards", str(protocol), "arm", str(state_dir), "--out", str(out), "--task", "B"]) == 2
    assert not out.exists()


def test_probe_carry_rates_a_scripted_carry_with_the_saved_critic(tmp_path: Path) -> None:
    """`tatd probe carry`: the scripted carry takes the held cube to its air target in every episode; the Q
    values are the saved critic's (a fresh critic gives others); bad input writes nothing."""
    import torch as th

    from protocols import probes

    protocol, snapshot, _ = _t_arm_snapshot(tmp_path)
    row = probes.carry(protocol, "arm", [snapshot], n=1).iloc[0]
    assert row["step"] == 600 and row["success_carry"] == 1.0 and row["return_carry"] > -10.0
    env = probes._probe_env("T", "placed, held")
    first = env.reset(seed=probes.EVAL_SEED)[0]
    env.close()
    batch = {k: th.as_tensor(v[None], dtype=th.float32) for k, v in first.items()}
    action = th.as_tensor(probes.carry_action(first)[None])
    saved, fresh = probes._arm_builder(protocol, "arm")(), probes._arm_builder(protocol, "arm")()
    state.load_policy(saved, snapshot)
    with th.no_grad():
        assert float(saved.policy.critic(batch, action)[0]) == pytest.approx(row["q_carry"], abs=1e-5)
        assert float(fresh.policy.critic(batch, action)[0]) != pytest.approx(row["q_carry"], abs=1e-3)
    out = tmp_path / "carry.csv"
    assert cli.main(["probe", "carry", str(protocol), "no", str(snapshot), "--out", str(out)]) == 2
    assert cli.main(["probe", "carry", str(protocol), "arm", str(snapshot), "--out", str(out), "--episodes", "0"]) == 2
    assert not out.exists()
    assert cli.main(["probe", "carry", str(protocol), "arm", str(snapshot), "--out", str(out), "--episodes", "1"]) == 0
    assert pd.read_csv(out)["q_carry"].tolist() == pytest.approx([row["q_carry"]])


def test_probe_cubes_reads_a_stage_s_policy_from_its_snapshot(tmp_path: Path) -> None:
    """`tatd probe cubes --protocol P --arm A STATE`: a stage snapshot's policy, networks and normaliser, acts
    as the run's policy at that point (the run ends where the snapshot is taken), not as a fresh model; a
    state without the protocol and arm, or with an arm the protocol lacks, writes nothing."""
    from envs import make_env
    from methods.policy import SB3Policy
    from protocols import probes

    protocol, snapshot, trained = _t_arm_snapshot(tmp_path)
    env = make_env("T")
    obs = [env.reset(seed=s)[0] for s in range(5)]
    env.close()
    policy, step = probes.state_policy(protocol, "arm", snapshot)
    ours = np.stack([policy.act(o) for o in obs])
    np.testing.assert_allclose(ours, np.stack([trained.act(o) for o in obs]), atol=1e-6)
    untrained = SB3Policy(probes._arm_builder(protocol, "arm")().policy)
    assert not np.allclose(ours, np.stack([untrained.act(o) for o in obs]), atol=1e-3)
    assert step == state.saved_progress(snapshot)["step"] == 600  # type: ignore[index]
    out = tmp_path / "cubes.csv"
    assert (
        cli.main(
            [
                "probe",
                "cubes",
                str(snapshot),
                "--protocol",
                str(protocol),
                "--arm",
                "arm",
                "--out",
                str(out),
                "--episodes",
                "2",
            ]
        )
        == 0
    )
    table = pd.read_csv(out)
    assert table["probe"].tolist() == [name for name, _, _ in probes.PROBES]
    assert (table["step"] == 600).all() and (table["source"] == str(snapshot)).all()
    folder = tmp_path / "trial"  # a trial folder, no --out: its probe.csv beside its policy
    trained.save(folder / "policy.pt")
    assert cli.main(["probe", "cubes", str(folder), "--episodes", "2"]) == 0
    assert len(pd.read_csv(folder / probes.CUBES_FILE)) == len(probes.PROBES)
    out.unlink()
    assert cli.main(["probe", "cubes", str(snapshot), "--out", str(out)]) == 2
    assert (
        cli.main(["probe", "cubes", str(snapshot), "--protocol", str(protocol), "--arm", "no", "--out", str(out)]) == 2
    )
    (tmp_path / "empty").mkdir()
    assert (
        cli.main(
            ["probe", "cubes", str(tmp_path / "empty"), "--protocol", str(protocol), "--arm", "arm", "--out", str(out)]
        )
        == 2
    )
    assert not out.exists()


def test_save_every_keeps_a_state_during_training_that_a_fresh_run_resumes_and_changes_nothing(
    tmp_path: Path,
) -> None:
    """With ``save_every`` the state is on disk while the run goes on (what a kill without a signal leaves):
    at the checkpoint of step s it holds the last cycle start at or past a multiple of 300. Saving changes
    nothing the run learns, and a fresh run resumes from a copy of such a state to the budget's end."""
    work, kept, seen = tmp_path / "work", tmp_path / "kept", []

    def on_checkpoint(step: int, policy: Any, extras: Any) -> None:
        saved = state.saved_progress(work)
        seen.append((step, saved and saved["step"]))
        if saved and not kept.exists():
            shutil.copytree(work, kept)

    saving = make_her("tatd_her", TINY)
    saving.save_every = 300
    saving.train("T", BUDGET, 0, on_checkpoint=on_checkpoint, workdir=work)
    assert seen == [(300, None), (600, 300), (900, 600), (1200, 900)]  # saved at each cycle start from 300
    assert state.saved_progress(work) is None  # gone at the budget's end, as always
    plain = make_her("tatd_her", TINY)
    plain.train("T", BUDGET, 0, workdir=tmp_path / "plain")
    with_saves, without = params(saving.model), params(plain.model)
    assert all(np.array_equal(with_saves[k], without[k]) for k in without) and with_saves.keys() == without.keys()

    resumed, calls = make_her("tatd_her", TINY), []
    resumed.train("T", BUDGET, 0, on_checkpoint=lambda step, *_: calls.append(step), workdir=kept)
    assert calls == [600, 900, 1200] and resumed.model.num_timesteps == 1200


def test_tatd_run_refuses_a_negative_save_every_and_hands_its_value_to_the_trial_process(tmp_path: Path) -> None:
    from protocols.runner import RunOptions, make_job
    from protocols.spec import load_protocol
    from protocols.trials import expand
    from protocols.worker import Job

    trial = expand(load_protocol("smoke"), ["her"])[0]
    job = make_job(trial, tmp_path, RunOptions(out=tmp_path, save_every=250_000))
    assert Job.from_json(json.loads(json.dumps(job.to_json()))).save_every == 250_000  # as the worker reads it
    assert cli.main(["run", "smoke", "--out", str(tmp_path / "x"), "--save-every", "-1"]) == 2
    assert not (tmp_path / "x").exists()


def test_stage_snapshots_keep_the_last_stage_s_state_where_delta_first_reaches_its_last_value(tmp_path: Path) -> None:
    """T alone, delta 5 -> 2.75 -> 0.5 cm, one rung at each passed checkpoint: the state of the cycle that first
    trains at 0.5 cm is kept beside T's end (a run that stops and resumes past it keeps that one), and a warm
    start from it that keeps delta goes on at 0.5 cm; a T at a fixed delta keeps none."""
    rule = {**TINY, "stages": ("T",), "delta_rule": "evaluated", "delta_level": 0.5, "delta_rungs": 2}
    passed: Callable[[int, Any, Any], dict[str, float]] = lambda s, p, e: {"success_delta_stage": 1.0}  # noqa: E731
    work, calls = tmp_path / "t", list[int]()
    stop = sigterm_at(3, calls)  # stopped at 900, past the final delta, then resumed to the end

    def passed_then_stop(step: int, policy: Any, extras: Any) -> dict[str, float]:
        stop(step, policy, extras)
        return passed(step, policy, extras)

    with pytest.raises(TrainingInterrupted):
        make_her("tatd_her", {**rule, "stage_snapshots": True}).train(
            "T", Budget(1500, 300), 0, on_checkpoint=passed_then_stop, workdir=work
        )
    make_her("tatd_her", {**rule, "stage_snapshots": True}).train(
        "T", Budget(1500, 300), 0, on_checkpoint=passed, workdir=work
    )
    snapshots = work / state.SNAPSHOTS
    assert sorted(p.name for p in snapshots.iterdir()) == ["T", "T" + state.AT_FINAL_DELTA]
    kept = state.saved_progress(snapshots / ("T" + state.AT_FINAL_DELTA)) or {}
    assert kept.get("step") == 600  # two checkpoints passed, two rungs: the cycle from step 600 trains at 0.5 cm

    seen: list[Any] = []
    snap = snapshots / ("T" + state.AT_FINAL_DELTA)
    on = make_her("tatd_her", {**rule, "init_from": str(snap), "init_keeps_delta": True})
    on.train("T", Budget(300, 300), 1, on_checkpoint=lambda s, p, e: seen.append(e["delta"]), workdir=tmp_path / "on")
    assert seen == pytest.approx([0.005])

    fixed = tmp_path / "fixed"  # A1 then T at a fixed delta (tatd_her_no_td's shape): T starts at its final delta
    fixed_delta = {**TINY, "stages": ("A1", "T"), "stage_snapshots": True, "delta_start": 0.005}
    make_her("tatd_her", fixed_delta).train("T", Budget(600, 300, {"A1": 300, "T": 300}), 0, workdir=fixed)
    assert sorted(p.name for p in (fixed / state.SNAPSHOTS).iterdir()) == ["A1", "T"]


def test_the_final_delta_snapshot_is_the_first_descent_s_and_replaces_one_another_run_left(tmp_path: Path) -> None:
    """Delta down to 0.5 cm (step 600), one rung back up at a failed 5 cm check (900), down again (1200): the
    snapshot stays the first descent's; a fresh run in the same folder replaces a snapshot left there."""
    rule = {**TINY, "stages": ("T",), "delta_rule": "evaluated", "delta_level": 0.5, "delta_rungs": 2}
    rule |= {"delta_back_level": 0.5, "stage_snapshots": True}

    def scores(step: int, policy: Any, extras: Any) -> dict[str, float]:
        return {"success_delta_stage": 1.0, "success_5cm_stage": float(step != 900)}

    other = tmp_path / "other"  # another run's state, saved at step 300, left as the snapshot
    with pytest.raises(TrainingInterrupted):
        make_her("tatd_her", TINY).train("T", Budget(600, 300), 1, on_checkpoint=sigterm_at(1, []), workdir=other)
    work, seen = tmp_path / "t", list[float]()
    kept = work / state.SNAPSHOTS / ("T" + state.AT_FINAL_DELTA)
    shutil.copytree(state.state_dir(other), kept / state.STATE)
    assert (state.saved_progress(kept) or {}).get("step") == 300

    def scored(step: int, policy: Any, extras: Any) -> dict[str, float]:
        seen.append(extras["delta"])
        return scores(step, policy, extras)

    make_her("tatd_her", rule).train("T", Budget(1500, 300), 0, on_checkpoint=scored, workdir=work)
    assert seen == pytest.approx([0.05, 0.0275, 0.005, 0.0275, 0.005])
    assert (state.saved_progress(kept) or {}).get("step") == 600


def test_a_warm_start_that_keeps_delta_goes_on_from_the_source_s_rung_in_the_same_stage(tmp_path: Path) -> None:
    rule = {**TINY, "stages": ("A2",), "delta_rule": "evaluated", "delta_level": 0.5, "delta_rungs": 4}
    work = tmp_path / "a2"
    passed: Callable[[int, Any, Any], dict[str, float]] = lambda s, p, e: {"success_delta_stage": 1.0}  # noqa: E731
    source = make_her("tatd_her", {**rule, "stage_snapshots": True})
    source.train("A2", Budget(600, 300), 0, on_checkpoint=passed, workdir=work)  # two checkpoints: two rungs down
    snap = work / state.SNAPSHOTS / "A2"
    assert [h["delta"] for h in source.history] == pytest.approx([0.05, 0.05 + (0.005 - 0.05) / 4])

    on = make_her("tatd_her", {**rule, "init_from": str(snap), "init_keeps_delta": True})
    seen: list[Any] = []
    on.train("A2", Budget(300, 300), 1, on_checkpoint=lambda s, p, e: seen.append(e["delta"]), workdir=tmp_path / "on")
    assert seen == pytest.approx([0.05 + 2 * (0.005 - 0.05) / 4])  # the source's rung, 2 of 4: not delta_start
    assert on.model.env is not None
    assert on.model.env.get_attr("delta") == pytest.approx([seen[0]] * 2)
    fresh = make_her("tatd_her", {**rule, "init_from": str(snap)})
    fresh.train("A2", Budget(300, 300), 1, on_checkpoint=lambda s, p, e: seen.append(e["delta"]), workdir=tmp_path)
    assert seen[-1] == pytest.approx(0.05)  # without it delta restarts at delta_start

    with pytest.raises(ValueError, match="stood in stage A2, this run starts in T"):
        on_t = {**rule, "stages": ("T",), "init_from": str(snap), "init_keeps_delta": True}
        make_her("tatd_her", on_t).train("T", Budget(300, 300), 1, workdir=tmp_path / "t")
    with pytest.raises(ValueError, match="needs a curriculum with delta_rule"):
        linear = {**TINY, "stages": ("A2",), "init_from": str(snap), "init_keeps_delta": True}
        make_her("tatd_her", linear).train("A2", Budget(300, 300), 1, workdir=tmp_path / "l")
    with pytest.raises(ValueError, match="init_keeps_delta takes delta from a warm start's state: set init_from"):
        make_her("tatd_her", {**rule, "init_keeps_delta": True})


RESEEDING = {
    **TINY,
    "placed_start": 0.5,
    "placed_cube": "either",
    "swap_cubes": 0.5,
    "greedy_share": 0.5,
    "air_ramp": 600,
    "relay_share": 0.5,
}
"""TINY with levers that draw at each reset (a placed start of either cube), per episode (greedy and relayed
episodes), and a reset setting that changes at each cycle start (T's air targets capped by a ramp)."""
LONG_T = Budget(1500, 300, {"A1": 600, "A2": 300, "T": 600})
"""BUDGET with two cycles of T, so that a state is saved inside T, where the ramp's cap has moved."""


def test_a_resumed_run_is_the_run_that_never_stopped(tmp_path: Path) -> None:
    """A run stopped by SIGTERM (here at the A1 -> A2 switch, where the curriculum redraws the episodes) or
    killed after any of its ``save_every`` states, then resumed, ends with the networks, buffer and counters of
    the same run never stopped: the saved state holds the episodes under way (each sub-env's reset, replayed
    with the air cap it was drawn under) and the per-episode draws, so the resumed run collects the same
    transitions bit for bit."""
    plain = make_her("tatd_her", RESEEDING)
    plain.train("T", LONG_T, 0, workdir=tmp_path / "plain")

    work, kept = tmp_path / "work", tmp_path / "kept"
    saving, calls = make_her("tatd_her", RESEEDING), cast(list[int], [])
    saving.save_every = 300

    def keep(step: int, policy: Any, extras: Any) -> None:
        saved = state.saved_progress(work)
        if saved is not None and not (kept / str(saved["step"])).exists():
            shutil.copytree(work, kept / str(saved["step"]))  # what a kill without a signal leaves

    saving.train("T", LONG_T, 0, on_checkpoint=keep, workdir=work)
    assert sorted(int(p.name) for p in kept.iterdir()) == [300, 600, 900, 1200]  # 1200: inside T, the cap moved
    stopped = make_her("tatd_her", RESEEDING)
    with pytest.raises(TrainingInterrupted):
        stopped.train("T", LONG_T, 0, on_checkpoint=sigterm_at(2, calls), workdir=tmp_path / "stopped")
    at_stop = state.saved_progress(tmp_path / "stopped")
    assert at_stop is not None and at_stop["step"] == 600
    for folder in [tmp_path / "stopped", *sorted(kept.iterdir())]:
        resumed = make_her("tatd_her", RESEEDING)
        resumed.train("T", LONG_T, 0, workdir=folder)
        mine, theirs = params(resumed.model), params(plain.model)
        assert mine.keys() == theirs.keys() and all(np.array_equal(mine[k], theirs[k]) for k in theirs), folder
        buf, ref = resumed.model.replay_buffer, plain.model.replay_buffer
        for key in ref.observations:
            np.testing.assert_array_equal(buf.observations[key][: ref.pos], ref.observations[key][: ref.pos])
        np.testing.assert_array_equal(buf.actions[: ref.pos], ref.actions[: ref.pos])
        counts = (resumed.model._n_updates, resumed.model._episode_num, resumed.model.num_timesteps)
        assert counts == (plain.model._n_updates, plain.model._episode_num, plain.model.num_timesteps)
