"""The committed reference experiments are stores of their protocols' trials, which the report and the figure read."""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from tiny import TINY_HER, Still

from envs.seeds import REFERENCE_EVAL
from report.reference import experiments, figure, milestones, runs, warm_started

ROOT = Path(__file__).resolve().parent.parent
PROTOCOLS = sorted((ROOT / "protocols" / "reference").glob("*.toml"))


@pytest.mark.parametrize("path", PROTOCOLS, ids=lambda p: p.stem)
def test_a_reference_store_holds_its_protocol_s_trials(path: Path) -> None:
    """`tatd run protocols/reference/NAME.toml --out results/reference/NAME` reruns exactly what is stored:
    every trial of the protocol is in the store under its id, finished or resumable."""
    from protocols import store
    from protocols.runner import pending
    from protocols.spec import load_protocol, registry_checker
    from protocols.trials import expand

    trials = expand(load_protocol(path, registry_checker()))
    root = ROOT / "results" / "reference" / path.stem
    for trial in trials:
        record = json.loads((root / trial.relpath / store.TRIAL_FILE).read_text())
        assert record["id"] == trial.id and record["status"] in ("done", "interrupted"), trial.relpath
        assert record["settings"]["eval"]["seed"] == REFERENCE_EVAL  # the old `tatd train`'s episodes
    _todo, done = pending(trials, root)
    assert {t.id for t in done} == {s.record["id"] for s in store.scan(root) if s.status == "done"}


def test_every_reference_store_is_read_by_the_report_and_the_figure(tmp_path: Path) -> None:
    from report.load import load_store

    stores = experiments(ROOT / "results" / "reference")
    assert {p.stem for p in PROTOCOLS} < {p.name for p in stores}  # the A2 ones warm-started: no protocol
    for root in stores:
        trials, evals = load_store(root)
        assert len(trials) and len(evals) and set(trials["status"]) <= {"done", "interrupted"}
    push = runs(ROOT / "results" / "reference" / "her_fetchpush")
    assert set(push["run"]) == {f"push_{a}_s{s}" for a in ("w8_bf16", "idle", "fp32") for s in (0, 1)}
    assert push.groupby("run")["minutes"].is_monotonic_increasing.all()
    assert warm_started(ROOT / "results" / "reference" / "tatd_her_A2_reanneal") == {
        "a2_join_percube_s0", "a2_reanneal_s0", "a2_reanneal_s1", "a2_reanneal_percube_s0", "a2_reanneal_percube_s1"
    }  # fmt: skip
    assert warm_started(ROOT / "results" / "reference" / "her_fetchpush") == set()
    for root in stores[:2]:
        shutil.copytree(root, tmp_path / root.name)
    assert figure(tmp_path).read_bytes().startswith(b"\x89PNG")


def test_milestones_find_the_first_evaluation_past_each_threshold_per_stage() -> None:
    df = pd.DataFrame(
        {
            "run": "r",
            "step": [10, 20, 30, 40, 50],
            "minutes": [1.0, 2.0, 3.0, 4.0, 5.0],
            "success": [0.0, 0.0, 0.0, 0.0, 0.1],
            "success_stage": [0.2, 0.6, 0.95, 0.3, 0.4],
            "stage": ["A1", "A1", "A1", "A2", "A2"],
        }
    )
    m = milestones(df).set_index("stage")
    assert m.loc["A1", "step_0.5"] == 20 and m.loc["A1", "minutes_0.9"] == 3.0 and m.loc["A1", "first_eval"] == 10
    assert pd.isna(m.loc["A2", "step_0.5"]) and m.loc["A2", "last_success"] == 0.4
    assert (m["metric"] == "success_stage").all()
    plain = milestones(df.drop(columns="success_stage").assign(stage="FetchPush-v4"))
    assert plain["metric"].tolist() == ["success"] and pd.isna(plain["step_0.5"].iloc[0])


def test_episodes_lists_each_evaluation_episode_of_a_saved_policy(tmp_path: Path) -> None:
    import methods
    from envs.seeds import REFERENCE_EVAL as EVAL_SEED
    from methods.base import Budget
    from protocols.cli import main
    from protocols.evaluation import evaluate
    from protocols.probes import EPISODES_FILE, episodes

    tiny = {"n_envs": 1, "episodes_per_env": 1, "gradient_steps": 2, "batch_per_env": 16, "buffer_size": 500}
    policy = methods.make_method("her", tiny).train("FetchReach-v4", Budget(100, 100), 0)
    table = episodes("FetchReach-v4", policy.save(tmp_path / "policy.pt"), n=3)
    assert table["episode"].tolist() == [0, 1, 2]
    assert (table["success"] == (table["final_distance"] < 0.05)).all()  # FetchReach's own 5 cm threshold
    assert (table[["goal_height", "goal_xy", "final_distance", "moved"]].abs() < 1.0).all().all()
    assert (episodes("FetchReach-v4", tmp_path / "policy.pt", n=3) == table).all().all()  # the same episodes
    scored = evaluate(policy, "FetchReach-v4", 3, EVAL_SEED)  # the episodes `tatd train` scores, the same way
    assert scored["success"] == table["success"].mean()
    assert scored["final_distance"] == pytest.approx(table["final_distance"].median())
    assert main(["probe", "episodes", "FetchReach-v4", str(tmp_path)]) == 0  # an old run folder: its episodes
    stored = pd.read_csv(tmp_path / EPISODES_FILE)
    assert stored["final_distance"].tolist() == pytest.approx(
        episodes("FetchReach-v4", tmp_path / "policy.pt", n=50)["final_distance"].tolist()
    )
    trial = tmp_path / "trial"  # a trial folder: the episodes it was scored on, from its eval.seed
    trial.mkdir()
    shutil.copy(tmp_path / "policy.pt", trial / "policy.pt")
    (trial / "trial.json").write_text(json.dumps({"policy_file": "policy.pt", "settings": {"eval": {"seed": 10_000}}}))
    assert main(["probe", "episodes", "FetchReach-v4", str(trial)]) == 0
    assert pd.read_csv(trial / EPISODES_FILE)["final_distance"].tolist() == pytest.approx(
        episodes("FetchReach-v4", trial / "policy.pt", n=50, seed=10_000)["final_distance"].tolist()
    )
    assert pd.read_csv(trial / EPISODES_FILE)["final_distance"].tolist() != stored["final_distance"].tolist()


def test_episodes_reads_an_unfinished_trials_saved_state_with_its_protocol_and_arm(tmp_path: Path) -> None:
    """`tatd probe episodes ENV STATE --protocol P --arm A --out CSV`: the policy saved in a run's state (a trial
    in flight has no policy.pt), on the arm's evaluation episodes; without the protocol, arm and out it writes
    nothing, and a trial folder without a policy says where its state is."""
    import methods
    from methods import state
    from methods.base import Budget
    from methods.policy import SB3Policy
    from protocols import probes
    from protocols.cli import main

    tiny = {"n_envs": 1, "episodes_per_env": 1, "gradient_steps": 2, "batch_per_env": 16, "buffer_size": 500}
    method = methods.make_method("her", tiny)
    method.save_every = 100
    running, work = tmp_path / "running", tmp_path / "trial" / "work"

    def keep(step: int, *_: object) -> None:  # the state a run in flight has on disk
        if state.saved_progress(running) and not work.exists():
            shutil.copytree(running, work)

    method.train("FetchReach-v4", Budget(300, 100), 0, on_checkpoint=keep, workdir=running)
    protocol = tmp_path / "p.toml"
    arm = "\n".join(f"{k} = {v}" for k, v in tiny.items())
    protocol.write_text(
        'name = "p"\ntask = "FetchReach-v4"\nseeds = [0]\n[budget]\ntotal_steps = 200\n'
        f'[eval]\ninterval = 100\ntask = "FetchReach-v4"\nseed = 10000\n[methods.arm]\nmethod = "her"\n{arm}\n'
    )
    out = tmp_path / "episodes.csv"
    bad = ["probe", "episodes", "FetchReach-v4", str(work / "state")]
    assert main(bad) == 2 and main([*bad, "--protocol", str(protocol), "--arm", "no", "--out", str(out)]) == 2
    (tmp_path / "trial" / "trial.json").write_text(json.dumps({"policy_file": "policy.pt"}))
    assert main(["probe", "episodes", "FetchReach-v4", str(tmp_path / "trial")]) == 2  # no policy yet
    assert not out.exists() and not (tmp_path / "trial" / probes.EPISODES_FILE).exists()
    assert main([*bad, "--protocol", str(protocol), "--arm", "arm", "--out", str(out)]) == 0
    stored = pd.read_csv(out)
    saved, step = probes.state_policy(protocol, "arm", work / "state")
    assert step >= 100 and stored["final_distance"].tolist() == pytest.approx(
        episodes_of(saved, seed=10_000)["final_distance"].tolist()  # the arm's eval.seed, not REFERENCE_EVAL
    )
    fresh = SB3Policy(probes._arm_builder(protocol, "arm")().policy)
    assert stored["final_distance"].tolist() != pytest.approx(
        episodes_of(fresh, seed=10_000)["final_distance"].tolist()
    )
    assert stored["final_distance"].tolist() != pytest.approx(episodes_of(saved, seed=None)["final_distance"].tolist())


def episodes_of(policy: object, seed: int | None) -> pd.DataFrame:
    from protocols.probes import episodes

    return episodes("FetchReach-v4", policy, n=50, seed=seed)


def test_probe_tells_the_seven_conditions_apart() -> None:
    from protocols.probes import PROBES, cubes

    table = cubes(Still(), n=12).set_index("probe")
    assert table.index.tolist() == [name for name, _, _ in PROBES]
    assert (table["success"] == 0.0).all() and (table["cube1_held"] == 0.0).all()
    held = ["T, cube 2 held", "T, cube 1 placed, cube 2 held"]
    assert (table.drop(index=held)["moved_cube2"] == 0.0).all()  # a still arm touches nothing
    assert (table.loc[held, "moved_cube2"] == 1.0).all()  # fingers not squeezing: the held cube drops
    for placed in ("A2, cube 1 placed", "T, cube 1 placed", "T, cube 1 placed, cube 2 held"):
        assert table.loc[placed, "cube1_placed"] == 1.0  # placed, and left there
    for unplaced in ("A1 goals", "A2 goals", "T goals", "T, cube 2 held"):
        assert table.loc[unplaced, "cube1_placed"] == 0.0  # 8 cm away
    assert table.loc["A1 goals", "dist_cube2"] < 1e-6 and table.loc["A2 goals", "dist_cube2"] > 0.08
    assert table.loc["T goals", "dist_cube2"] > table.loc["A2 goals", "dist_cube2"]  # the same layout, lifted
    assert (table.drop(index="A1 goals")["cube2_near"] == 0.0).all()


class Carry:
    """``tatd probe carry``'s script on every row: carries a held cube, picks up none."""

    def act(self, obs: dict[str, np.ndarray], deterministic: bool = True) -> np.ndarray:
        from protocols.probes import carry_action

        return np.stack([carry_action({k: v[i] for k, v in obs.items()}) for i in range(len(obs["observation"]))])


def test_probe_s_held_start_gives_cube_2_to_the_gripper_on_t_goals() -> None:
    """The "T, cube 2 held" probe starts the "T goals" episodes with cube 2 in the closed gripper: a policy that only
    carries brings it to the air target there and nowhere else."""
    from protocols.probes import cubes

    table = cubes(Carry(), n=8).set_index("probe")
    for held in ("T, cube 2 held", "T, cube 1 placed, cube 2 held"):
        assert table.loc[held, "cube2_near"] == 1.0 and table.loc[held, "dist_cube2"] < 0.02
        assert table.loc[held, "near_low"] == table.loc[held, "near_high"] == 1.0  # both halves of the heights
    assert table.loc[["A1 goals", "A2 goals"], ["near_low", "near_high"]].isna().all().all()  # table targets
    assert table.loc["T, cube 1 placed, cube 2 held", "cube1_placed"] == 1.0  # carried over it, not into it
    assert table.loc["T goals", "cube2_near"] == 0.0 and table.loc["T goals", "moved_cube2"] == 0.0


def test_probe_s_t_goals_are_its_a2_episodes_with_cube_2_s_target_lifted() -> None:
    """A "T goals" episode differs from its "A2 goals" twin (same seed) in cube 2's target height alone, by a
    height T draws; a T reset of the same seed would give other cubes in about half the episodes."""
    from envs import make_env
    from envs.two_cube import AIR_HEIGHT
    from protocols.probes import _probe_env

    a2, t, t_own = _probe_env("A2", ""), _probe_env("T", ""), make_env("T")
    other = 0
    for seed in range(20):
        twin, lifted = a2.reset(seed=seed)[0], t.reset(seed=seed)[0]
        np.testing.assert_array_equal(twin["achieved_goal"], lifted["achieved_goal"])
        np.testing.assert_array_equal(twin["desired_goal"][:5], lifted["desired_goal"][:5])
        assert AIR_HEIGHT[0] <= lifted["desired_goal"][5] - twin["desired_goal"][5] <= AIR_HEIGHT[1]
        assert lifted["desired_goal"][5] == t.unwrapped.goal[5]  # the env scores the lifted target
        other += not np.array_equal(t_own.reset(seed=seed)[0]["achieved_goal"], twin["achieved_goal"])
    assert other > 0  # why the probe lifts A2's targets instead of resetting T
    for env in (a2, t, t_own):
        env.close()


def test_place_probe_follows_each_episode_s_cubes_by_its_seed(tmp_path: Path) -> None:
    """`tatd probe place`: under a still arm every cube stays where the episode's reset put it, so each
    row's distances are that reset's, across two evaluation batches (10 env copies, reused for episodes
    10 and 11), nothing drifts and no cube comes near its target; a missing policy writes nothing."""
    from envs.two_cube import TwoCubeEnv
    from protocols import cli, probes

    table = probes.placement(Still(), n=12, seed=7)
    assert table["episode"].tolist() == list(range(12)) and (table["success"] == 0.0).all()
    for i, row in table.iterrows():
        obs, _ = TwoCubeEnv(task="T").reset(seed=7 + int(i))
        for k in (1, 2):
            start = np.linalg.norm(obs["achieved_goal"][3 * k - 3 : 3 * k] - obs["desired_goal"][3 * k - 3 : 3 * k])
            assert row[f"cube{k}_final"] == pytest.approx(start, abs=2e-3) and row[f"cube{k}_drift"] < 2e-3
            assert row[f"cube{k}_near_step"] == -1
        assert row["goal2_height"] == pytest.approx(obs["desired_goal"][5] - obs["achieved_goal"][5], abs=1e-3)
    assert table["cube1_final"].nunique() == 12  # twelve layouts, not one repeated
    out = tmp_path / "place.csv"
    assert cli.main(["probe", "place", str(tmp_path), "--out", str(out)]) == 2 and not out.exists()


def test_handover_probe_values_and_lifts_the_episodes_that_never_move_cube_2(tmp_path: Path) -> None:
    """`tatd probe handover`: under an arm that never moves (with two DDPG critics to read), no episode moves
    cube 2 or brings cube 1 near, so every row is probed at step 25: the smaller critic's values there, and each
    lift replaces the arm's actions for its length; no lift lets a still arm succeed. A policy without a critic
    of actions, or a folder without a policy, gets one line and exit 2, with nothing written."""
    import torch as th

    import methods
    from methods.base import Budget
    from methods.policy import SB3Policy
    from protocols import cli, probes
    from protocols.evaluation import make_env

    settings = {**TINY_HER, "twin_critics": True}
    model = methods.make_method("her", settings).build("T", Budget(300, 150), 0, None)[0]  # type: ignore[attr-defined]
    acted = []

    class StillCritic(SB3Policy):
        def act(self, obs: Mapping[str, np.ndarray], deterministic: bool = True) -> np.ndarray:
            acted.append(1)
            return np.zeros(4, dtype=np.float32)

    table = probes.handover(StillCritic(model.policy), n=3, seed=7, lifts=(2, 4))
    assert table["episode"].tolist() == [0, 1, 2] and (table["moved_cube2"] == 0.0).all()
    assert (table["cube1_near_step"] == -1.0).all() and (table["success"] == 0.0).all()
    assert (table[["success_lift2", "success_lift4"]] == 0.0).all().all()
    assert len(acted) == 3 * (150 + 1 + (150 - 2) + (150 - 4))  # each run, the look at t0, the lifted runs
    env = make_env("T")  # the first episode at step 25, replayed: the smaller critic of each action
    obs, _ = env.reset(seed=7)
    for _ in range(25):
        obs, *_ = env.step(np.zeros(4, dtype=np.float32))
    batch, _ = model.policy.obs_to_tensor({k: np.asarray(v) for k, v in obs.items()})
    for column, action in (("q_policy", np.zeros(4)), ("q_stay", probes.STAY), ("q_lift", probes.LIFT)):
        with th.no_grad():
            values = model.policy.critic(batch, th.as_tensor(action, dtype=th.float32)[None])
        assert table[column][0] == pytest.approx(min(float(v) for v in values), abs=1e-5)
    assert float(values[0]) != pytest.approx(float(values[1]))  # two critics: the minimum is a choice
    with pytest.raises(ValueError, match="no critic of actions"):
        probes.handover(Still(), n=1)
    out = tmp_path / "handover.csv"
    assert cli.main(["probe", "handover", str(tmp_path), "--out", str(out)]) == 2 and not out.exists()


def test_approach_tells_a_cube_knocked_off_from_one_placed_loosely() -> None:
    """A cube brought within 0.3 cm at step 2, then pushed 1 cm away: closest 0.3 cm, first within 1 cm
    at step 2, drift 1 cm; one that stops 0.8 cm short: closest = final, no drift."""
    from protocols.probes import approach

    target = np.zeros(3)
    knocked = np.array([[0.05, 0, 0], [0.02, 0, 0], [0.003, 0, 0], [0.003, 0, 0], [0.013, 0, 0]])
    assert approach(knocked, target) == pytest.approx({"final": 0.013, "closest": 0.003, "near_step": 2, "drift": 0.01})
    loose = np.array([[0.05, 0, 0], [0.02, 0, 0], [0.008, 0, 0]])
    assert approach(loose, target) == pytest.approx({"final": 0.008, "closest": 0.008, "near_step": 2, "drift": 0.0})
    assert approach(loose, target, near=0.005)["near_step"] == -1


def test_last_checkpoints_give_each_run_its_last_row_and_best_stage_success() -> None:
    from report.reference import last_checkpoints

    df = pd.DataFrame(
        {
            "run": ["a", "a", "a", "b"],
            "step": [30, 10, 20, 10],
            "stage": ["A2", "A1", "A2", "A1"],
            "success": [0.0, 0.0, 0.0, 0.1],
            "success_stage": [0.2, 0.9, 0.4, 0.3],
            "dist_cube1_stage": [0.03, 0.001, 0.02, 0.05],
        }
    )
    table = last_checkpoints(df).set_index("run")
    assert table.loc["a", "step"] == 30 and table.loc["a", "stage"] == "A2"  # by step, not by row order
    assert table.loc["a", "success_stage"] == 0.2 and table.loc["a", "best_success_stage"] == 0.9
    assert table.loc["a", "dist_cube1_stage"] == 0.03 and "dist_cube2_stage" not in table  # only what was recorded
    assert table.loc["b", "best_success_stage"] == 0.3
