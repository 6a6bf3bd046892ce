"""Issue #17's defects in what is compared: each test fails on the code the issue was filed against."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tiny import TINY_HER

import envs
import methods
from envs import seeds
from methods.base import Budget
from methods.core import HerDDPG
from protocols.spec import ProtocolError, load_protocol, registry_checker
from protocols.trials import expand

SHIPPED = sorted(Path(methods.__file__).resolve().parent.parent.joinpath("protocols").glob("*.toml"))
TINY_PPO = {"n_envs": 1, "episodes_per_env": 1, "batch_size": 50, "n_epochs": 1}


def _layout(task: str, seed: int) -> np.ndarray:
    obs, _ = envs.make_env(task).reset(seed=seed)
    return np.concatenate([obs["achieved_goal"], obs["desired_goal"]])


def test_no_demonstrated_layout_is_an_evaluation_layout() -> None:
    method = methods.make_method("overcoming", {**TINY_HER, "demos": 3, "demo_batch": 8})
    model, _ = method.build("T", Budget(300, 150), seed=0, workdir=None)  # type: ignore[attr-defined]
    demo = model.demo_buffer
    starts = np.concatenate(
        [demo.observations["achieved_goal"][0:450:150, 0], demo.observations["desired_goal"][0:450:150, 0]], axis=1
    )
    for protocol in map(load_protocol, SHIPPED):
        evaluated = np.stack([_layout("T", protocol.eval.seed + i) for i in range(protocol.eval.episodes)])
        gaps = np.abs(starts[:, None] - evaluated[None]).max(axis=-1)  # (demo, evaluation episode)
        assert gaps.min() > 1e-3, f"{protocol.name}: a demonstration starts from an evaluation layout"
    for seed in range(5):  # and by construction: the seed ranges of the three kinds are disjoint
        assert set(seeds.demo_seeds(seed, 100)).isdisjoint(range(10_000, 10_050))
    assert not set(seeds.TRAIN) & set(seeds.EVAL) and not set(seeds.EVAL) & set(seeds.DEMO)


def test_seeds_outside_their_range_are_refused(tmp_path: Path) -> None:
    text = Path(SHIPPED[0]).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("seed = 10000", "seed = 5"))
    with pytest.raises(ProtocolError, match=r"eval\.seed: evaluation seeds 5"):
        load_protocol(bad)
    with pytest.raises(ValueError, match="training seed 9999 with 8 envs"):
        methods.make_method("her").build("T", Budget(300, 150), seed=9999, workdir=None)  # type: ignore[attr-defined]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_no_two_methods_of_a_shipped_protocol_are_the_same_experiment(path: Path) -> None:
    protocol = load_protocol(path, registry_checker())
    trials = {t.method: t for t in expand(protocol, seeds=[0])}
    for a, b in itertools.combinations(trials, 2):
        assert trials[a].config != trials[b].config, f"{a} and {b} resolve to the same config"
    if "tatd_her" in trials and "tatd_her_no_tatd" in trials:  # w/o TATD = TATD-HER's settings, no curriculum
        curriculum = {"stages", "delta_start", "delta_end", "delta_rule", "delta_level", "delta_rungs"}
        curriculum |= {"delta_window", "delta_back_level", "delta_hold_level", "delta_hold_steps", "delta_final_train"}
        curriculum |= {"explore_delta", "smooth_delta", "twin_delta", "action_l2_final"}  # what follows delta
        curriculum |= {"reward_delta", "reward_delta_final"}
        curriculum |= {"stage_snapshots"}  # what a run keeps of its stages, not how it learns
        full, ablation = trials["tatd_her"].config, trials["tatd_her_no_tatd"].config
        assert {k: v for k, v in full.items() if k not in curriculum} == {
            k: v for k, v in ablation.items() if k not in curriculum
        }
        assert tuple(ablation["stages"]) == ("T",) and ablation["delta_start"] == ablation["delta_end"]


@pytest.mark.parametrize("name", list(methods.REGISTRY))
def test_every_method_trains_on_the_task_it_is_given(name: str) -> None:
    overrides = (
        TINY_PPO if name == "ppo" else {**TINY_HER, **({"demos": 2, "demo_batch": 8} if name == "overcoming" else {})}
    )
    method = methods.make_method(name, overrides)
    calls: list = []
    method.train("A1", Budget(300, 150), 0, on_checkpoint=lambda s, p, e: calls.append(e))
    assert method.model.env.get_attr("task") == ["A1"]  # type: ignore[attr-defined]
    assert [e["stage"] for e in calls] == ["A1", "A1"]


def test_a_curriculum_run_on_a2_stops_its_curriculum_at_a2() -> None:
    method = methods.make_method("tatd_her", TINY_HER)
    assert method.stages("A2") == ("A1", "A2") and method.stages("TwoCube-T-v0") == ("A1", "A2", "T")  # type: ignore[attr-defined]
    assert methods.make_method("her").stages("A2") == ("A2",)  # type: ignore[attr-defined]
    assert methods.make_method("her").stages("FetchPush-v4") == ("FetchPush-v4",)  # type: ignore[attr-defined]


def test_every_episode_and_update_of_a_stage_runs_under_that_stage(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first episode after each switch is drawn under the new task, and each cycle's updates run under
    the task and delta its episodes were collected with."""
    at_update: list[tuple[str, float]] = []
    train = HerDDPG.train

    def recording_train(self: HerDDPG, *args: Any, **kwargs: Any) -> None:
        env = self.get_env()
        assert env is not None
        at_update.append((env.get_attr("task")[0], env.get_attr("delta")[0]))
        train(self, *args, **kwargs)

    monkeypatch.setattr(HerDDPG, "train", recording_train)
    method = methods.make_method("tatd_her", {**TINY_HER, "anneal_fraction": 1.0})
    method.train("T", Budget(1800, 900, {"A1": 600, "A2": 600, "T": 600}), 0)
    buf = method.model.replay_buffer  # type: ignore[attr-defined]
    goals, cubes = buf.observations["desired_goal"][:1800:150, 0], buf.observations["achieved_goal"][:1800:150, 0]
    rest = envs.TwoCubeEnv().height_offset
    for episode, (goal, cube) in enumerate(zip(goals, cubes, strict=True)):
        stage = ("A1", "A2", "T")[episode // 4]
        if stage == "A1":
            np.testing.assert_allclose(goal[3:], cube[3:], atol=1e-6)  # A1: cube 2's target is its start
        elif stage == "A2":
            assert np.linalg.norm(goal[3:] - cube[3:]) > 0.05 and abs(goal[5] - rest) < 1e-6
        else:
            assert goal[5] - rest > 0.04  # T: the second target is in the air
    tasks = [task for task, _ in at_update]
    assert tasks == ["A1"] * 4 + ["A2"] * 4 + ["T"] * 4
    deltas = [delta for _, delta in at_update]
    assert deltas[0] == pytest.approx(0.05) and deltas[4] == pytest.approx(0.05)  # a stage's first cycle: 5 cm
