"""``tatd run --reuse STORE``: a curriculum trial goes on from another trial's stage snapshot where their
settings cannot differ (``protocols.reuse``), and only there."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest

from protocols import cli, store
from protocols.reuse import shared_stages

TINY = {"n_envs": 2, "episodes_per_env": 1, "gradient_steps": 2, "batch_per_env": 16, "buffer_size": 2_000}
"""Two sub-envs, one 150-step episode each per 300-step cycle (as tests/test_resume.py)."""


def protocol(tmp_path: Path, name: str, extra: str = "") -> Path:
    """A three-stage TATD-HER protocol of 1200 steps (A1 600, A2 300, T 300) keeping its stage snapshots."""
    tiny = "\n".join(f"{k} = {v}" for k, v in TINY.items())
    path = tmp_path / f"{name}.toml"
    path.write_text(
        f'name = "{name}"\ntask = "T"\nseeds = [0]\n[budget]\ntotal_steps = 1200\n'
        "stage_steps = { A1 = 600, A2 = 300, T = 300 }\n[eval]\ninterval = 300\nepisodes = 1\n"
        f'[methods.tatd_her]\n{tiny}\nstages = ["A1", "A2", "T"]\nstage_snapshots = true\n{extra}'
    )
    return path


def rows(folder: Path) -> list[dict[str, str]]:
    """A trial's evaluation rows without the columns of wall time."""
    return [{k: v for k, v in r.items() if "time" not in k} for r in store.read_evals(folder / store.EVALS_FILE)]


T_ONLY = "grasped_start = 0.5\nhold_air = 0.5\nair_ramp = 600\nair_relabel = 0.5\n"


def test_a_trial_that_differs_in_t_levers_goes_on_from_the_a2_snapshot_it_would_have_reached(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old, new = tmp_path / "old", tmp_path / "new"
    assert cli.main(["run", str(protocol(tmp_path, "p")), "--out", str(old), "--workers", "1", "--yes"]) == 0
    levers = protocol(tmp_path, "p", T_ONLY)
    assert cli.main(["run", str(levers), "--out", str(tmp_path / "scratch"), "--workers", "1", "--yes"]) == 0
    scratch = rows(tmp_path / "scratch/tatd_her/seed-0")
    before = [r for r in scratch if int(r["step"]) <= 900]
    assert before == [r for r in rows(old / "tatd_her/seed-0") if int(r["step"]) <= 900]  # what makes reuse sound
    assert len(before) == 3 and scratch != rows(old / "tatd_her/seed-0")  # T's own rows differ

    (new / "tatd_her/seed-0/work/state").mkdir(parents=True)  # what a reuse cut before its record leaves
    (new / "tatd_her/seed-0/work/state/params.pt").write_text("cut")
    capsys.readouterr()
    assert cli.main(["run", str(levers), "--out", str(new), "--workers", "1", "--yes", "--reuse", str(old)]) == 0
    assert "1 of them go on from a saved state, with 300 of their 1,200 training steps left" in capsys.readouterr().out
    assert sorted(p.name for p in (new / "tatd_her/seed-0/work/stages").iterdir()) == ["A1", "A2", "T"]
    record = store.read_json(new / "tatd_her/seed-0" / store.TRIAL_FILE) or {}
    assert record["status"] == "done" and record["resumed_at_step"] == 900
    reused = record["reused"]
    assert (reused["stage"], reused["step"], reused["differs_in"]) == (
        "A2",
        900,
        ["air_ramp", "air_relabel", "grasped_start", "hold_air"],
    )
    assert reused["id"] == (store.read_json(old / "tatd_her/seed-0" / store.TRIAL_FILE) or {})["id"] != record["id"]
    got = rows(new / "tatd_her/seed-0")
    assert got[:3] == before and [int(r["step"]) for r in got[3:]] == [1200] and got[3]["stage"] == "T"
    # the rerun of the same command leaves the finished trial alone
    trial = new / "tatd_her/seed-0"
    kept = {name: (trial / name).read_bytes() for name in (store.TRIAL_FILE, store.EVALS_FILE)}
    assert cli.main(["run", str(levers), "--out", str(new), "--workers", "1", "--yes", "--reuse", str(old)]) == 0
    assert {name: (trial / name).read_bytes() for name in kept} == kept


def test_arms_of_one_protocol_go_on_from_one_trial_s_snapshot_with_reuse_method(tmp_path: Path) -> None:
    """Two arms (labels of tatd_her) that differ from the source only on T go on from its A2 snapshot with
    ``--reuse-method tatd_her``; without it each looks for a trial of its own label and none is there (exit 2,
    nothing written), and ``--reuse-method`` without ``--reuse`` is refused."""
    old, new = tmp_path / "old", tmp_path / "new"
    assert cli.main(["run", str(protocol(tmp_path, "p")), "--out", str(old), "--workers", "1", "--yes"]) == 0
    tiny = "\n".join(f"{k} = {v}" for k, v in TINY.items())
    common = f'method = "tatd_her"\n{tiny}\nstages = ["A1", "A2", "T"]\nstage_snapshots = true\n'
    arms = tmp_path / "arms.toml"
    arms.write_text(
        'name = "arms"\ntask = "T"\nseeds = [0]\n[budget]\ntotal_steps = 1200\n'
        "stage_steps = { A1 = 600, A2 = 300, T = 300 }\n[eval]\ninterval = 300\nepisodes = 1\n"
        f"[methods.grasped]\n{common}grasped_start = 0.5\n[methods.ramp]\n{common}air_ramp = 600\n"
    )
    run = ["run", str(arms), "--out", str(new), "--workers", "1", "--yes", "--reuse", str(old)]
    assert cli.main(run) == 2 and not new.exists()  # no old/grasped, no old/ramp
    assert cli.main([*run[:-2], "--reuse-method", "tatd_her"]) == 2 and not new.exists()
    assert cli.main([*run, "--reuse-method", "tatd_her"]) == 0
    source = rows(old / "tatd_her/seed-0")[:3]
    for arm, lever in (("grasped", "grasped_start"), ("ramp", "air_ramp")):
        record = store.read_json(new / arm / "seed-0" / store.TRIAL_FILE) or {}
        reused = record["reused"]
        assert record["status"] == "done" and (reused["stage"], reused["differs_in"]) == ("A2", [lever])
        assert rows(new / arm / "seed-0")[:3] == source


def test_reuse_at_names_the_snapshot_and_refuses_one_the_source_has_not_kept_yet(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A source still training (its A2 and T snapshots not yet written): plain ``--reuse`` silently goes on
    from A1, ``--reuse-at A2`` refuses in one line with nothing written, as does a stage the two do not train
    alike (T), and a trial begun here from another snapshot; on the full source ``--reuse-at A1`` takes A1's
    snapshot although A2's is there, its rows to A1's end the source's."""
    old = tmp_path / "old"
    assert cli.main(["run", str(protocol(tmp_path, "p")), "--out", str(old), "--workers", "1", "--yes"]) == 0
    levers = protocol(tmp_path, "p", T_ONLY)
    young = tmp_path / "young"
    shutil.copytree(old, young)
    for stage in ("A2", "T"):
        shutil.rmtree(young / "tatd_her/seed-0/work/stages" / stage)
    run = ["run", str(levers), "--workers", "1", "--yes"]
    capsys.readouterr()
    for source, at, why in ((young, "A2", "has no A2 snapshot"), (old, "T", "T is not a stage it trains as")):
        out = tmp_path / f"{source.name}-{at}"
        assert cli.main([*run, "--out", str(out), "--reuse", str(source), "--reuse-at", at]) == 2
        assert why in capsys.readouterr().err and not out.exists()
    assert cli.main([*run, "--out", str(tmp_path / "x"), "--reuse-at", "A2"]) == 2  # needs --reuse
    assert not (tmp_path / "x").exists()
    cases: list[tuple[Path, str | None, list[str], int]] = [
        (young, None, ["A1"], 600),
        (old, "A1", ["A1"], 600),
        (old, "A2", ["A1", "A2"], 900),
    ]
    for source, where, stages, step in cases:
        out = tmp_path / f"{source.name}-{where}-run"
        extra = ["--reuse-at", where] if where else []
        assert cli.main([*run, "--out", str(out), "--reuse", str(source), *extra]) == 0
        record = store.read_json(out / "tatd_her/seed-0" / store.TRIAL_FILE) or {}
        reused = record["reused"]
        assert record["status"] == "done" and (reused["stages"], reused["stage"], reused["step"]) == (
            stages,
            stages[-1],
            step,
        )
        got, source_rows = rows(out / "tatd_her/seed-0"), rows(source / "tatd_her/seed-0")
        upto = [r for r in source_rows if int(r["step"]) <= step]
        assert len(upto) == step // 300 and got[: len(upto)] == upto  # copied, not retrained
    # a trial begun here from A1's snapshot, then stopped: --reuse-at A2 will not quietly go on with it
    begun = tmp_path / "young-None-run/tatd_her/seed-0"
    record = store.read_json(begun / store.TRIAL_FILE) or {}
    store.atomic_write_json(begun / store.TRIAL_FILE, {**record, "status": "interrupted"})
    shutil.copytree(begun / "work/stages/A1/state", begun / "work/state")  # its saved state, as a stop leaves one
    capsys.readouterr()
    assert cli.main([*run, "--out", str(begun.parent.parent), "--reuse", str(old), "--reuse-at", "A2"]) == 2
    assert "has begun from A1" in capsys.readouterr().err


def test_a_trial_that_differs_only_at_t_s_final_delta_goes_on_from_that_snapshot(tmp_path: Path) -> None:
    """T's delta 1 m -> 0.5 m in two rungs that the runner's evaluation passes at once (every cube lies within
    0.75 m of its target): the source keeps T's state where it first trains at 0.5 m (step 1200), and a trial
    that differs in ``action_l2_final`` alone goes on from there, its rows to 1200 the source's."""
    tiny = "\n".join(f"{k} = {v}" for k, v in TINY.items())

    def arms(extra: str) -> Path:
        path = tmp_path / "final.toml"
        path.write_text(
            'name = "final"\ntask = "T"\nseeds = [0]\n[budget]\ntotal_steps = 1500\n'
            "stage_steps = { A1 = 300, A2 = 300, T = 900 }\n[eval]\ninterval = 300\nepisodes = 1\n"
            f'[methods.tatd_her]\n{tiny}\nstages = ["A1", "A2", "T"]\nstage_snapshots = true\n'
            'delta_rule = "evaluated"\ndelta_start = 1.0\ndelta_end = 0.5\ndelta_rungs = 2\ndelta_level = 0.5\n'
            f"{extra}"
        )
        return path

    old, new = tmp_path / "old", tmp_path / "new"
    assert cli.main(["run", str(arms("")), "--out", str(old), "--workers", "1", "--yes"]) == 0
    source = rows(old / "tatd_her/seed-0")
    assert [(r["stage"], float(r["delta"])) for r in source][-3:] == [("T", 1.0), ("T", 0.75), ("T", 0.5)]
    assert sorted(p.name for p in (old / "tatd_her/seed-0/work/stages").iterdir()) == ["A1", "A2", "T", "T-final_delta"]
    quiet = arms("action_l2_final = 0.1\n")
    assert cli.main(["run", str(quiet), "--out", str(new), "--workers", "1", "--yes", "--reuse", str(old)]) == 0
    record = store.read_json(new / "tatd_her/seed-0" / store.TRIAL_FILE) or {}
    assert (record["reused"]["stage"], record["reused"]["step"]) == ("T-final_delta", 1200)
    assert record["status"] == "done" and rows(new / "tatd_her/seed-0")[:4] == source[:4]


def test_reuse_is_refused_in_one_line_with_nothing_written_where_a_difference_acts_early(tmp_path: Path) -> None:
    old = tmp_path / "old"
    assert cli.main(["run", str(protocol(tmp_path, "p")), "--out", str(old), "--workers", "1", "--yes"]) == 0
    for extra, out in (('reward = "per_cube"\n', "reward"), ("actor_lr = 5e-4\n", "lr")):
        path = protocol(tmp_path, "p", extra)
        assert cli.main(["run", str(path), "--out", str(tmp_path / out), "--yes", "--reuse", str(old)]) == 2
        assert not (tmp_path / out).exists()
    path = protocol(tmp_path, "p", T_ONLY)
    assert cli.main(["run", str(path), "--out", str(tmp_path / "x"), "--yes", "--reuse", str(tmp_path / "none")]) == 2
    assert cli.main(["run", str(path), "--out", str(tmp_path / "x"), "--reuse", str(old), "--backend", "ray"]) == 2
    assert not (tmp_path / "x").exists()


def test_shared_stages_end_where_a_differing_setting_first_acts() -> None:
    base: dict[str, Any] = {"seed": 0, "config": {"stages": ["A1", "A2", "T"], "air_target": 0.0}}
    grasped = {**base, "config": {**base["config"], "grasped_start": 0.5}}
    assert shared_stages(base, grasped) == (["A1", "A2"], ["grasped_start"])
    handover = {**base, "config": {**base["config"], "handover_start": 0.5}}  # T's resets only
    assert shared_stages(base, handover) == (["A1", "A2"], ["handover_start"])
    arm = {**grasped, "method": "grasped", "base": "tatd_her"}  # an arm's label trains nothing; its method does
    assert shared_stages({**base, "method": "tatd_her"}, arm) == (["A1", "A2"], ["grasped_start"])
    assert shared_stages({**base, "method": "her"}, arm)[0] == []
    ramp = {**base, "config": {**base["config"], "air_ramp": 1000, "air_ramp_start": 0.2}}
    assert shared_stages(base, ramp) == (["A1", "A2"], ["air_ramp", "air_ramp_start"])
    twin = {**base, "config": {**base["config"], "twin_delta": True}}  # T's critic targets only
    assert shared_stages(base, twin) == (["A1", "A2"], ["twin_delta"])
    tight_reward = {**base, "config": {**base["config"], "reward_delta": True}}  # T's sampler reward only
    assert shared_stages(twin, tight_reward) == (["A1", "A2"], ["reward_delta", "twin_delta"])
    final_reward = {**tight_reward, "config": {**tight_reward["config"], "reward_delta_final": True}}
    assert shared_stages(tight_reward, final_reward) == (["A1", "A2"], ["reward_delta_final"])
    hold = {**base, "config": {**base["config"], "delta_rule": "evaluated", "delta_hold_level": 0.9}}
    assert shared_stages({**base, "config": {**base["config"], "delta_rule": "evaluated"}}, hold) == (
        ["A1", "A2"],
        ["delta_hold_level"],
    )  # the curriculum's last stage only
    short = {**hold, "config": {**hold["config"], "stages": ["A1", "T"]}}
    assert shared_stages({**short, "config": {**short["config"], "delta_hold_level": None}}, short)[0] == ["A1"]
    on_a2 = {**hold, "task": "A2"}  # a trial on A2 trains A1, A2: its last stage, where the hold acts, is A2
    assert shared_stages({**on_a2, "config": {**on_a2["config"], "delta_hold_level": None}}, on_a2)[0] == ["A1"]
    margin = {**base, "config": {**base["config"], "delta_final_train": 0.003}}  # the last stage only, as the hold
    assert shared_stages(base, margin) == (["A1", "A2", "T-final_delta"], ["delta_final_train"])  # up to T's last delta
    capped = {**hold, "config": {**hold["config"], "delta_hold_steps": 2_000_000}}  # the hold's limit, as the hold
    assert shared_stages(hold, capped) == (["A1", "A2"], ["delta_hold_steps"])
    quiet = {**base, "config": {**base["config"], "action_l2_final": 0.1}}  # the actor's penalty on the last stage
    assert shared_stages(base, quiet) == (["A1", "A2", "T-final_delta"], ["action_l2_final"])
    assert (
        shared_stages(margin, {**margin, "config": {**margin["config"], "action_l2_final": 0.1}})[0][-1]
        == "T-final_delta"
    )
    mixed = {**margin, "config": {**margin["config"], "grasped_start": 0.5}}  # with one that acts from T's start
    assert shared_stages(base, mixed)[0] == ["A1", "A2"]
    held_a2 = {**base, "config": {**base["config"], "air_target": 0.5, "hold_air": 0.5}}
    assert shared_stages(grasped, held_a2)[0] == ["A1"]  # air_target acts on A2, and hold_air with it
    assert shared_stages(base, {**base, "config": {**base["config"], "relabel": "per_cube"}})[0] == []
    air = {**base, "config": {**base["config"], "air_target": 0.5}}
    assert shared_stages(air, {**air, "config": {**air["config"], "hold_air": 0.5}})[0] == ["A1"]  # A2 lifts too
    held = {**base, "config": {**base["config"], "hold_air": 0.5}}
    assert shared_stages(base, {**held, "seed": 1}) == ([], ["seed", "hold_air"])
    assert shared_stages(base, base) == (["A1", "A2", "T"], [])
