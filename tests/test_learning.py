"""Learning tests (SB3's third test kind): a method passes a success threshold. Marked ``expensive``:
deselected by ``make test``, run with ``make test-expensive`` (FetchReach ~2 min, TATD-HER on A1 ~26 min
on idle cores)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pandas as pd
import pytest

import methods
from methods.base import Budget
from protocols.evaluation import evaluate
from protocols.runner import RunOptions, run
from protocols.spec import parse_protocol, registry_checker
from protocols.trials import expand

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
    path = ROOT / "protocols" / "paper_recipe.toml"
    recipe = tomllib.loads(path.read_text())  # its own [shared] table, merged by the protocol parser as in a run
    tatd_her = {**recipe["methods"]["tatd_her"], "stages": ["A1"], "stage_snapshots": False}
    raw = {
        **recipe,
        "task": "A1",
        "seeds": [0],
        "budget": {"total_steps": A1_STEPS},
        "eval": {**recipe["eval"], "interval": 100_000, "task": "A1"},
        "methods": {"tatd_her": tatd_her},
    }
    out = tmp_path / "store"
    summary = run(expand(parse_protocol(raw, path, registry_checker())), RunOptions(out=out))
    assert len(summary.done) == 1 and not summary.failed
    last = pd.read_csv(out / "tatd_her" / "seed-0" / "evals.csv").iloc[-1]
    assert last["step"] >= A1_STEPS
    assert last["success_5cm"] >= 0.25, last.to_dict()
