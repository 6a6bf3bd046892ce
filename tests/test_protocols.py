"""Protocol files: the shipped ones parse; every bad case is one line naming file, key and problem (exit 2)."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

from protocols import cli, store
from protocols.spec import ProtocolError, load_protocol, registry_checker, resolve_path
from protocols.trials import expand

PAPER_ORDER = [
    "tatd_her",
    "reward_shaping",
    "overcoming",
    "her",
    "ddpg",
    "ppo",
    "tatd_her_no_tatd",
    "tatd_her_no_her",
    "tatd_her_no_ta",
    "tatd_her_no_td",
]

GOOD = """
name = "t"
task = "FakeReach-v0"
seeds = [0, 1]
[budget]
total_steps = 400
stage_steps = { A1 = 100, A2 = 100, T = 200 }
[eval]
interval = 100
episodes = 4
task = "FakeReach-v0"
[methods.fake_curriculum]
[methods.fake_flat]
final_gain = 0.5
"""

CHECK = registry_checker("fake_methods")


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "p.toml"
    path.write_text(text)
    return path


SHIPPED = ["smoke", "quick", "paper", "paper_working", "paper_recipe"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_protocols_have_every_method_in_paper_order(name: str) -> None:
    protocol = load_protocol(name)  # found by name in protocols/
    assert [m.name for m in protocol.methods] == PAPER_ORDER
    assert protocol.eval.task == "T" and protocol.eval.delta == 0.005
    assert sum(protocol.budget.stage_steps.values()) == protocol.budget.total_steps
    assert len(protocol.seeds) == (5 if name.startswith("paper") else 1)


@pytest.mark.parametrize(
    "path", sorted(Path(__file__).parents[1].joinpath("protocols").rglob("*.toml")), ids=lambda p: p.stem
)
def test_every_shipped_protocol_loads_and_expands_into_trials(path: Path) -> None:
    """A typo in a shipped protocol (a setting, a value out of range, a stage budget) stops it here, not at the
    start of a run that a researcher set going for hours."""
    protocol = load_protocol(path)
    trials = expand(protocol)
    assert trials and {t.method for t in trials} == {m.name for m in protocol.methods}


def test_a_shipped_protocol_is_found_by_name_in_protocols_or_a_folder_of_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from protocols import spec

    assert resolve_path("quick") == spec.SHIPPED_DIR / "quick.toml"
    assert resolve_path("her_fetchpush.toml") == spec.SHIPPED_DIR / "reference" / "her_fetchpush.toml"
    assert load_protocol("her_fetchpush").name == "her_fetchpush"
    for folder in ("a", "b"):  # a name in two folders is ambiguous; one at the top level wins
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "x.toml").write_text("")
    monkeypatch.setattr(spec, "SHIPPED_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match=r"several shipped protocols have this name \(a/x.toml, b/x.toml\)"):
        resolve_path("x")
    (tmp_path / "x.toml").write_text("")
    assert resolve_path("x") == tmp_path / "x.toml"
    with pytest.raises(FileNotFoundError, match="no such protocol file"):
        resolve_path("y")
    with pytest.raises(FileNotFoundError, match="no such protocol file"):
        resolve_path("a/y")


def test_paper_and_working_share_everything_but_the_ddpg_setting() -> None:
    """The faithful protocol gives every DDPG-based method but HER (as published) the paper's learning
    rates; the working one gives them all one other setting; PPO, HER, budgets, seeds and evaluation are
    the same in both."""
    paper, working = load_protocol("paper"), load_protocol("paper_working")
    assert (paper.budget, paper.seeds, paper.eval) == (working.budget, working.seeds, working.eval)
    for faithful, work in zip(paper.methods, working.methods, strict=True):
        if faithful.name in ("ppo", "her"):
            assert dict(faithful.overrides) == dict(work.overrides) == {}
            continue
        assert dict(faithful.overrides) == {"actor_lr": 3e-4, "critic_lr": 1e-4}
        assert dict(work.overrides) == {"actor_lr": 1e-3, "critic_lr": 1e-3, "gradient_steps": 120}


def test_paper_recipe_gives_the_shared_levers_to_every_method_alike() -> None:
    """Fig. 1(d) with the recipe: paper_working's tables, seeds and evaluation, with one set of levers on
    every method but PPO (no replay buffer); TATD-HER's curriculum in its own table and in each ablation's that
    keeps that part of it."""
    working, recipe = load_protocol("paper_working"), load_protocol("paper_recipe")
    assert (working.seeds, working.eval) == (recipe.seeds, recipe.eval)
    shared = {
        **{"relabel": "per_cube", "swap_cubes": 0.5, "placed_start": 0.5, "placed_cube": "either"},
        **{"layout": "fetch_a2", "goal_norm": "workspace"},
        **{"twin_critics": True, "target_noise": 0.2, "twin_target": "mean"},
    }
    curriculum = {"delta_rule": "evaluated", "delta_level": 0.5, "delta_rungs": 9, "explore_delta": True}
    follows_delta = {"smooth_delta": True, "twin_delta": True, "reward_delta": True, "reward_delta_final": True}
    recipe_curriculum = {**curriculum, **follows_delta, "stage_snapshots": True}
    own = {name: recipe_curriculum for name in ("tatd_her", "tatd_her_no_her", "tatd_her_no_ta")}
    own["tatd_her_no_td"] = {"stage_snapshots": True}  # delta fixed at 0.5 cm: nothing follows it
    for work, with_levers in zip(working.methods, recipe.methods, strict=True):
        levers = {} if work.name == "ppo" else shared
        expected = {**levers, **work.overrides, **own.get(work.name, {})}
        assert dict(with_levers.overrides) == expected, work.name


def test_a2_compare_trains_its_methods_as_paper_recipe_does_on_the_episodes_of_the_recipes_a2_rows() -> None:
    """The A2 comparison stands beside the recipe's A2 rows only while its methods keep paper_recipe's settings
    and its evaluation is the recipe's (episodes, seed, delta), on A2."""
    recipe, compare = load_protocol("paper_recipe"), load_protocol("a2_compare")
    same = {m.name: m for m in recipe.methods}
    assert compare.methods and all(dict(m.overrides) == dict(same[m.name].overrides) for m in compare.methods)
    assert (compare.task, compare.eval.task) == ("A2", "A2")
    assert (compare.eval.episodes, compare.eval.seed, compare.eval.delta) == (
        recipe.eval.episodes,
        recipe.eval.seed,
        recipe.eval.delta,
    )


def test_quick_is_the_paper_table_at_a_short_budget() -> None:
    """The quick table compares the methods at paper.toml's settings: equal learning rates for every
    DDPG-based method, not each method's registry defaults."""
    paper, quick = load_protocol("paper"), load_protocol("quick")
    assert [(m.name, dict(m.overrides)) for m in quick.methods] == [(m.name, dict(m.overrides)) for m in paper.methods]
    assert quick.eval.task == paper.eval.task and quick.eval.delta == paper.eval.delta


def test_good_protocol_values(tmp_path: Path) -> None:
    protocol = load_protocol(write(tmp_path, GOOD), CHECK)
    assert protocol.seeds == (0, 1)
    assert protocol.budget.total_steps == 400
    assert dict(protocol.budget.stage_steps) == {"A1": 100, "A2": 100, "T": 200}
    assert protocol.eval.episodes == 4 and protocol.eval.delta == 0.005
    assert dict(protocol.method("fake_flat").overrides) == {"final_gain": 0.5}


BAD = [
    ("name = [", "(file)", "not valid TOML"),
    (GOOD.replace("[methods.fake_flat]", "[methods.nope]"), "methods.nope", "unknown method 'nope'"),
    (GOOD.replace("final_gain = 0.5", "learning_rat = 0.1"), "methods.fake_flat", "unknown setting"),
    (GOOD.replace("seeds = [0, 1]", "seeds = []"), "seeds", "empty seed list"),
    (GOOD.replace("seeds = [0, 1]", "seeds = [0, 1, 0]"), "seeds", "duplicate seeds [0]"),
    (GOOD.replace("seeds = [0, 1]", "seeds = [0, 'a']"), "seeds", "list of integers"),
    (GOOD.replace("seeds = [0, 1]\n", ""), "seeds", "missing"),
    (GOOD.replace("total_steps = 400", "total_steps = 0"), "budget.total_steps", "positive integer"),
    (GOOD.replace("A1 = 100", "A1 = -5"), "budget.stage_steps.A1", "positive integer"),
    (GOOD.replace("T = 200", "T = 100"), "budget.stage_steps", "sums to 300"),
    (GOOD.replace("interval = 100", "interval = 0"), "eval.interval", "positive integer"),
    (GOOD.replace("episodes = 4", "episodes = 2.5"), "eval.episodes", "must be int"),
    (GOOD.replace('name = "t"', 'name = "t"\nbudjet = 3'), "budjet", "unknown key"),
    (GOOD + "[cost]\nsteps_per_second_fp32 = 0\n", "cost.steps_per_second_fp32", "must be positive"),
    (GOOD.replace("[methods.fake_curriculum]\n[methods.fake_flat]\nfinal_gain = 0.5", ""), "methods", "missing table"),
    (GOOD + "[shared]\nfinal_gain = 0.7\n", "methods.fake_flat.final_gain", "also set in [shared]"),
    (GOOD + "[shared]\nfinal_gan = 0.7\n", "methods.fake_curriculum", "final_gan"),
    (GOOD.replace("final_gain = 0.5", "shared = false"), "methods.fake_flat.shared", "no [shared] setting"),
    (
        GOOD + "[shared]\nsleep_s = 0.0\n[methods.x]\nmethod = 'fake_flat'\nshared = 1\n",
        "methods.x.shared",
        "true or false",
    ),
]


@pytest.mark.parametrize(("text", "key", "problem"), BAD, ids=[b[1] + ":" + b[2][:12] for b in BAD])
def test_bad_protocol_is_one_clear_line(tmp_path: Path, text: str, key: str, problem: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ProtocolError) as info:
        load_protocol(path, CHECK)
    message = str(info.value)
    assert message.startswith(f"{path}: {key}: ")
    assert problem in message
    assert "\n" not in message


def test_shared_settings_reach_every_method_but_one_that_leaves_them(tmp_path: Path) -> None:
    """A fair comparison in one table: [shared] settings are every method's overrides, and so part of every
    trial's id, as if each table had set them; a method that cannot take them says so in its own table."""
    text = GOOD.replace("[methods.fake_flat]\nfinal_gain = 0.5", "[methods.fake_flat]\n[methods.alone]\n")
    text += "method = 'fake_flat'\nshared = false\n[shared]\nfinal_gain = 0.5\n"
    protocol = load_protocol(write(tmp_path, text), CHECK)
    assert [dict(m.overrides) for m in protocol.methods] == [{"final_gain": 0.5}, {"final_gain": 0.5}, {}]
    by_table = load_protocol(
        write(tmp_path, GOOD.replace("[methods.fake_curriculum]", "[methods.fake_curriculum]\nfinal_gain = 0.5")), CHECK
    )
    ids = {t.method: t.id for t in expand(protocol, methods_module="fake_methods")}
    same = {t.method: t.id for t in expand(by_table, methods_module="fake_methods")}
    assert ids["fake_curriculum"] == same["fake_curriculum"] and ids["fake_flat"] == same["fake_flat"]
    assert expand(protocol, ["alone"], methods_module="fake_methods")[0].config["final_gain"] == 1.0


def test_cli_bad_protocol_exits_2_and_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("TATD_METHODS_MODULE", "fake_methods")
    path = write(tmp_path, GOOD.replace("seeds = [0, 1]", "seeds = [3, 3]"))
    out = tmp_path / "results"
    assert cli.main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"tatd run: error: {path}: seeds: duplicate seeds [3]"
    assert not out.exists()
    # a --seeds override is checked the same way
    assert cli.main(["run", str(write(tmp_path, GOOD)), "--seeds", "1,1", "--out", str(out)]) == 2
    assert "--seeds: duplicate seeds [1]" in capsys.readouterr().err
    assert cli.main(["run", str(tmp_path / "missing.toml")]) == 2
    assert "no such protocol file" in capsys.readouterr().err
    for key, line in (("task", 'task = "FakeReach-v0"\nseeds'), ("eval.task", 'task = "FakeReach-v0"\n[methods')):
        text = GOOD.replace(line, line.replace("FakeReach-v0", "FakeRech-v0"), 1)
        assert text != GOOD
        assert cli.main(["run", str(write(tmp_path, text)), "--out", str(out)]) == 2  # a misspelt env: no trial
        assert f": {key}: unknown task or env id 'FakeRech-v0'" in capsys.readouterr().err
    assert not out.exists()


def test_cli_refuses_a_run_whose_trials_another_run_is_writing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("TATD_METHODS_MODULE", "fake_methods")
    out, path = tmp_path / "results", write(tmp_path, GOOD)
    trials = expand(load_protocol(path, CHECK), methods_module="fake_methods")
    with store.trial_locks(out, [t.relpath for t in trials]) as busy:  # the same command, still running
        assert busy == {}
        assert cli.main(["run", str(path), "--out", str(out)]) == 2
    holder = f"{socket.gethostname()} {os.getpid()}"
    assert capsys.readouterr().err == (
        f"tatd run: error: {out}: another run (host pid: {holder}) is writing the trials left to run here (4); "
        "wait for it, or run other methods or seeds\n"
    )
    assert not out.exists()  # the holder's lock folders went with it; the refused run wrote nothing


def test_expansion_and_ids(tmp_path: Path) -> None:
    protocol = load_protocol(write(tmp_path, GOOD), CHECK)
    trials = expand(protocol, methods_module="fake_methods")
    assert [(t.method, t.seed) for t in trials] == [
        ("fake_curriculum", 0),
        ("fake_curriculum", 1),
        ("fake_flat", 0),
        ("fake_flat", 1),
    ]
    ids = [t.id for t in trials]
    assert len(set(ids)) == 4 and all(len(i) == 12 for i in ids)
    assert ids == [t.id for t in expand(protocol, methods_module="fake_methods")]  # stable
    flat = trials[2]
    assert flat.config["final_gain"] == 0.5 and flat.config["sleep_s"] == 0.0  # resolved, defaults included
    assert flat.relpath == Path("fake_flat/seed-0")
    # the id depends on settings, not on the protocol's name; spelling a default out changes nothing
    renamed = load_protocol(write(tmp_path, GOOD.replace('name = "t"', 'name = "other"')), CHECK)
    assert [t.id for t in expand(renamed, methods_module="fake_methods")] == ids
    spelled = GOOD.replace("[methods.fake_curriculum]", "[methods.fake_curriculum]\nfinal_gain = 1.0")
    assert expand(load_protocol(write(tmp_path, spelled), CHECK), methods_module="fake_methods")[0].id == ids[0]
    changed = load_protocol(write(tmp_path, GOOD.replace("episodes = 4", "episodes = 5")), CHECK)
    assert not set(ids) & {t.id for t in expand(changed, methods_module="fake_methods")}
    # --methods / --seeds
    subset = expand(protocol, ["fake_flat"], [7], methods_module="fake_methods")
    assert [(t.method, t.seed) for t in subset] == [("fake_flat", 7)]
    with pytest.raises(ProtocolError, match="--methods: \\['her'\\] not in this protocol"):
        expand(protocol, ["her"], methods_module="fake_methods")


def test_the_committed_quick_results_are_the_quick_protocol_s_trials() -> None:
    """A new config field must not change the ids of trials that do not use it: the committed
    ``results/quick`` would stop belonging to ``quick.toml`` (the runner refuses to mix them)."""
    root = Path(__file__).resolve().parents[1]
    trials = expand(load_protocol(root / "protocols/quick.toml"))
    committed = {
        (r["method"], r["seed"]): r["id"]
        for r in (json.loads(p.read_text()) for p in (root / "results/quick").glob("*/seed-*/trial.json"))
    }
    assert len(committed) == len(trials) and committed == {(t.method, t.seed): t.id for t in trials}


def test_seed_in_init_from_gives_each_seed_its_own_start_and_leaves_other_paths_alone(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
name = "w"
task = "T"
seeds = [0, 1]
[budget]
total_steps = 1000
[methods.per_seed]
method = "tatd_her"
init_from = "runs/a2_s{seed}"
[methods.one_state]
method = "tatd_her"
init_from = "runs/a2_s1"
""",
    )
    trials = {(t.method, t.seed): t for t in expand(load_protocol(path))}
    for seed in (0, 1):
        per_seed = trials["per_seed", seed]
        assert per_seed.config["init_from"] == per_seed.overrides["init_from"] == f"runs/a2_s{seed}"
        assert trials["one_state", seed].config["init_from"] == "runs/a2_s1"
    assert trials["per_seed", 1].config == trials["one_state", 1].config  # the same state: the same settings
