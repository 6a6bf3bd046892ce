"""Learning tests (SB3's third test kind): a method passes a success threshold. Marked ``expensive``:
deselected by ``make test``, run with ``make test-expensive`` (FetchReach ~2 min, TATD-HER on A1 ~26 min
on idle cores)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pandas as pd
import pytest

import methods
from methods.base import Budget
from protocols.cli import main
from protocols.evaluation import evaluate

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.expensive
def test_her_core_learns_fetch_reach() -> None:
    """The DDPG+HER core solves gymnasium-robotics' FetchReach (HER's easiest task) in 20k steps."""
    method = methods.make_method("her", {"n_envs": 2, "buffer_size": 100_000})
    policy = method.train("FetchReach-v4", Budget(20_000, 20_000), seed=0)
    assert evaluate(policy, "FetchReach-v4", episodes=50, seed=1_000_000)["success"] >= 0.9


A1_STEPS = 800_000
"""The budget of the A1 learning test: at 800k steps the recipe's TATD-HER rows from scratch scored 0.64, 0.54 and
0.44 at 5 cm on A1 (``results/paper_recipe_v5/tatd_her/seed-{0,1,2}``); ~26 min on one idle core."""


@pytest.mark.expensive
def test_tatd_her_with_the_recipe_learns_a1(tmp_path: Path) -> None:
    """TATD-HER at ``paper_recipe``'s settings, run by the protocol runner on A1 alone, places cube 1 within 5 cm
    in a quarter of the runner's A1 episodes by 800k steps: the curriculum, the sampler's levers, the two-cube
    env and the evaluation learn together (the recipe's three seeds scored 0.44 or more there)."""
    recipe = tomllib.loads((ROOT / "protocols" / "paper_recipe.toml").read_text())
    settings = {**recipe["shared"], **recipe["methods"]["tatd_her"], "stages": ["A1"], "stage_snapshots": False}
    protocol = tmp_path / "a1.toml"
    protocol.write_text(
        "\n".join(
            [
                'name = "a1_learning"',
                'task = "A1"',
                "seeds = [0]",
                "[budget]",
                f"total_steps = {A1_STEPS}",
                "[eval]",
                "interval = 100_000",
                "episodes = 50",
                'task = "A1"',
                "delta = 0.005",
                "seed = 10000",
                "[methods.tatd_her]",
                *(f"{key} = {json.dumps(value)}" for key, value in settings.items()),
            ]
        )
    )
    out = tmp_path / "store"
    assert main(["run", str(protocol), "--out", str(out), "--workers", "1", "--yes"]) == 0
    last = pd.read_csv(out / "tatd_her" / "seed-0" / "evals.csv").iloc[-1]
    assert last["step"] >= A1_STEPS
    assert last["success_5cm"] >= 0.25, last.to_dict()
