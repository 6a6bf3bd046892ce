"""Learning tests (SB3's third test kind): a method passes a success threshold. Marked ``expensive``:
deselected by ``make test``, run with ``make test-expensive`` (minutes on 2 cores)."""

from __future__ import annotations

import pytest

import methods
from methods.base import Budget
from protocols.evaluation import evaluate


@pytest.mark.expensive
def test_her_core_learns_fetch_reach() -> None:
    """The DDPG+HER core solves gymnasium-robotics' FetchReach (HER's easiest task) in 20k steps."""
    method = methods.make_method("her", {"n_envs": 2, "buffer_size": 100_000})
    policy = method.train("FetchReach-v4", Budget(20_000, 20_000), seed=0)
    assert evaluate(policy, "FetchReach-v4", episodes=50, seed=1_000_000)["success"] >= 0.9
