"""The committed reference curves are cut from `tatd train --out` runs with their provenance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from report.reference import collect, figure, milestones, warm_started


def _run(folder: Path, seed: int) -> Path:
    folder.mkdir()
    pd.DataFrame(
        {
            "step": [10, 20],
            "minutes": [0.1, 0.2],
            "success": [0.0, 0.5],
            "seed": seed,
            "stage": "A1",
            "delta": 0.005,
            "q_mean": [-1.0, -2.0],
        }
    ).to_csv(folder / "evals.csv", index=False)
    info = {"command": f"tatd train her --seed {seed}", "commit": "abc"}
    if seed:  # a resumed run, warm-started from another's state
        info |= {
            "resumes": [{"command": "...", "commit": "def", "at_step": 20}],
            "warm_start": [{"state": "s", "step": 9}],
        }
    (folder / "run.json").write_text(json.dumps(info))
    return folder


def test_collect_keeps_the_reference_columns_and_provenance(tmp_path: Path) -> None:
    runs = [_run(tmp_path / "a", 0), _run(tmp_path / "b", 1)]
    path = collect("demo", runs, out=tmp_path / "ref")
    df = pd.read_csv(path)
    assert list(df.columns) == ["run", "step", "minutes", "success", "delta", "stage", "seed"]
    assert df["run"].tolist() == ["a", "a", "b", "b"] and df["success"].tolist() == [0.0, 0.5, 0.0, 0.5]
    meta = json.loads((tmp_path / "ref" / "demo.json").read_text())
    assert [m["command"] for m in meta] == ["tatd train her --seed 0", "tatd train her --seed 1"]
    assert [m["run"] for m in meta] == ["a", "b"] and "resumes" not in meta[0] and "warm_start" not in meta[0]
    assert meta[1]["resumes"] == [{"at_step": 20, "commit": "def"}] and meta[1]["warm_start"] == [
        {"state": "s", "step": 9}
    ]
    assert figure(tmp_path / "ref").read_bytes().startswith(b"\x89PNG")
    assert warm_started(tmp_path / "ref" / "demo.json") == {"b"}  # marked * in the figure
    older = tmp_path / "older.json"  # a run from before the lineage was recorded: its command names the state
    older.write_text(json.dumps([{"run": "c", "command": "tatd train tatd_her --set init_from=runs/x"}, {"run": "d"}]))
    assert warm_started(older) == {"c"} and warm_started(tmp_path / "none.json") == set()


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
    assert main(["probe", "episodes", "FetchReach-v4", str(tmp_path), "--seed", str(EVAL_SEED)]) == 0  # stored
    assert (
        pd.read_csv(tmp_path / EPISODES_FILE)["success"].tolist()
        == episodes("FetchReach-v4", tmp_path / "policy.pt", n=50)["success"].tolist()
    )


class _Still:
    """A policy that never moves: the arm holds its pose and the fingers their opening."""

    def act(self, obs: dict, deterministic: bool = True) -> np.ndarray:
        return np.zeros((len(obs["observation"]), 4), dtype=np.float32)


def test_probe_tells_the_three_conditions_apart() -> None:
    from protocols.probes import PROBES, cubes

    table = cubes(_Still(), n=12).set_index("probe")
    assert table.index.tolist() == [name for name, _, _ in PROBES]
    assert (table["success"] == 0.0).all() and (table["cube1_held"] == 0.0).all()
    assert (table["moved_cube2"] == 0.0).all()  # a still arm touches nothing
    assert table.loc["A2, cube 1 placed", "cube1_placed"] == 1.0  # placed, and left there
    assert table.loc["A1 goals", "cube1_placed"] == table.loc["A2 goals", "cube1_placed"] == 0.0  # 8 cm away
    assert table.loc["A1 goals", "dist_cube2"] < 1e-6 and table.loc["A2 goals", "dist_cube2"] > 0.08
