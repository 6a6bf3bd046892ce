"""Every method trains through the one interface; the core's details behave as HER's do."""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import torch as th
from tiny import TINY_HER as ONE_STEP

import envs
import methods
from envs.two_cube import TwoCubeEnv
from methods.base import Budget
from methods.buffer import CurriculumHerBuffer
from methods.curriculum import Curriculum, Stage, delta_schedule
from methods.policy import SB3Policy

TINY_HER = {**ONE_STEP, "gradient_steps": 2}
TINY: dict[str, dict] = {name: dict(TINY_HER) for name in methods.REGISTRY}
TINY["ppo"] = {"n_envs": 1, "episodes_per_env": 1, "batch_size": 50, "n_epochs": 1}
TINY["overcoming"] = {**TINY_HER, "demos": 2, "demo_batch": 8}
BUDGET = Budget(total_steps=300, eval_interval=150)


def _train(name: str, seed: int = 0, budget: Budget = BUDGET) -> tuple[methods.Method, SB3Policy, list]:
    method = methods.make_method(name, TINY[name])
    calls: list = []
    policy = method.train("T", budget, seed, on_checkpoint=lambda s, p, e: calls.append((s, dict(e))))
    assert isinstance(policy, SB3Policy)
    return method, policy, calls


def _obs(seed: int = 3) -> dict[str, np.ndarray]:
    obs, _ = envs.make_env("T").reset(seed=seed)
    return obs


@pytest.mark.parametrize("name", list(methods.REGISTRY))
def test_every_method_trains_a_step_and_acts_in_bounds(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # SB3's logger would make its folders here
    method, policy, calls = _train(name)
    assert not list(tmp_path.glob("SB3-*"))  # no empty SB3-<time> folder left by learn()
    assert method.model._n_updates >= 1  # type: ignore[attr-defined]
    assert [s for s, _ in calls] == [150, 300]  # the runner is handed the policy at each interval
    assert all("stage" in e and "delta" in e for _, e in calls)
    action = policy.act(_obs())
    assert action.shape == (4,) and np.all(np.abs(action) <= 1.0)
    batch = {k: np.stack([v, v]) for k, v in _obs().items()}
    assert policy.act(batch).shape == (2, 4)


@pytest.mark.parametrize("name", ["her", "ppo"])
def test_the_last_checkpoint_scores_the_policy_the_run_returns(name: str) -> None:
    """SB3 trains after each collection: the checkpoint at the run's last step comes after those updates, so
    its row scores the policy that is stored, while the one before it saw the policy before its cycle's updates."""
    method = methods.make_method(name, TINY[name])
    acted: list[np.ndarray] = []
    policy = method.train("T", BUDGET, 0, on_checkpoint=lambda s, p, e: acted.append(p.act(_obs())))
    assert len(acted) == 2
    np.testing.assert_array_equal(acted[-1], policy.act(_obs()))
    assert not np.array_equal(acted[0], acted[-1])


@pytest.mark.parametrize("name", ["her", "ppo"])
def test_same_seed_same_first_updates(name: str) -> None:
    params = [_train(name, seed=7)[1].policy.parameters_to_vector() for _ in range(2)]
    np.testing.assert_array_equal(params[0], params[1])
    other = _train(name, seed=8)[1].policy.parameters_to_vector()
    assert not np.array_equal(params[0], other)


@pytest.mark.parametrize("name", ["tatd_her", "ppo"])
def test_save_load_and_torchscript_give_the_same_actions(name: str, tmp_path: Path) -> None:
    _, policy, _ = _train(name)
    loaded = SB3Policy.load(policy.save(tmp_path / "policy.pt"))
    obs = {k: np.stack([v, v * 1.01]) for k, v in _obs().items()}
    np.testing.assert_allclose(policy.act(obs), loaded.act(obs), atol=1e-6)
    scripted = th.jit.load(str(policy.export_torchscript(tmp_path / "actor.ts")))
    with th.no_grad():
        out = scripted(
            th.as_tensor(obs["observation"], dtype=th.float32),
            th.as_tensor(obs["desired_goal"], dtype=th.float32),
        )
    np.testing.assert_allclose(out.numpy(), policy.act(obs), atol=1e-5)


def test_normaliser_stats_reach_every_network() -> None:
    method, policy, _ = _train("her")
    exts = list(methods.network.extractors(policy.policy))
    assert len(exts) == 2  # online (actor = critic's) and target
    model = method.model  # type: ignore[attr-defined]
    np.testing.assert_allclose(exts[0].obs_mean.numpy(), model.normalizer.obs.mean, rtol=1e-5, atol=1e-6)
    for ext in exts[1:]:
        assert th.equal(ext.obs_std, exts[0].obs_std) and th.equal(ext.goal_mean, exts[0].goal_mean)
    assert float(exts[0].obs_std.min()) >= 0.01 - 1e-7  # HER's floor


def test_delta_schedule_matches_eq_1() -> None:
    assert delta_schedule(0, 100, 0.05, 0.005) == pytest.approx(0.05)
    assert delta_schedule(50, 100, 0.05, 0.005) == pytest.approx(0.0275)
    assert delta_schedule(100, 100, 0.05, 0.005) == pytest.approx(0.005)
    assert delta_schedule(1000, 100, 0.05, 0.005) == pytest.approx(0.005)


def test_curriculum_ends_a_stage_at_its_budget_or_when_converged() -> None:
    cur = Curriculum([Stage("A1", 1000, 4), Stage("A2", 1000, 4), Stage("T", 1000, 4)], 0.05, 0.005, 0.9)
    deltas = []
    for step in range(100, 1100, 100):
        deltas.append(cur.delta)
        cur.end_cycle(step)
    assert deltas[:5] == pytest.approx([0.05, 0.03875, 0.0275, 0.01625, 0.005])
    assert cur.stage.task == "A2" and cur.delta == pytest.approx(0.05)  # budget of A1 spent at 1000
    cur.observe({"success_stage": 0.5})
    assert not cur.end_cycle(1100)
    cur.observe({"success_stage": 0.95})
    assert cur.end_cycle(1200) and cur.stage.task == "T"
    cur.observe({"success_stage": 1.0})
    assert not cur.end_cycle(5000) and cur.stage.task == "T"  # the last stage never ends early


def test_tatd_her_walks_its_stages_and_logs_them() -> None:
    method = methods.make_method("tatd_her", TINY["tatd_her"])
    calls: list = []
    method.train(
        "T",
        Budget(900, 150, {"A1": 300, "A2": 300, "T": 300}),
        0,
        on_checkpoint=lambda s, p, e: calls.append((s, e)),
    )
    assert [e["stage"] for _, e in calls] == ["A1", "A1", "A2", "A2", "T", "T"]
    # eq. (1) over the first half of each 300-step stage: 5 cm at its first checkpoint, 0.5 cm at its second
    assert [e["delta"] for _, e in calls] == pytest.approx([0.05, 0.005] * 3)
    for step, e in calls:  # a share of the episodes finished so far (one env, 150 steps an episode)
        finished = step // 150
        assert e["train_moved_cube2"] * finished == pytest.approx(round(e["train_moved_cube2"] * finished))
    tasks = method.model.env.get_attr("task")  # type: ignore[attr-defined]
    assert tasks == ["T"]


def test_changing_delta_or_task_changes_stored_rewards() -> None:
    env = envs.make_env("T")
    base = cast(TwoCubeEnv, env.unwrapped)
    buf = CurriculumHerBuffer(
        100,
        env.observation_space,
        env.action_space,
        env=None,
        n_sampled_goal=0,
        compute_reward=lambda ag, g: base.compute_reward(ag, g, None),
    )
    obs, _ = env.reset(seed=0)
    ep = {
        "obs": np.repeat(obs["observation"][None], 11, 0),
        "actions": np.zeros((10, 4)),
        "rewards": -np.ones(10),
    }
    goal = obs["desired_goal"].copy()
    ag = goal + np.array([0.02, 0, 0, 0.02, 0, 0])  # both cubes 2 cm from their targets
    ep["achieved_goal"] = np.repeat(ag[None], 11, 0)
    ep["desired_goal"] = np.repeat(goal[None], 11, 0)
    buf.add_episode(ep)
    base.set_difficulty(0.05)
    assert np.all(buf.sample(16).rewards.numpy() == 0)
    base.set_difficulty(0.005)
    assert np.all(buf.sample(16).rewards.numpy() == -1)
    ag2 = goal + np.array([0.002, 0, 0, 0.2, 0, 0])  # cube 1 placed, cube 2 far away
    buf2 = CurriculumHerBuffer(
        100,
        env.observation_space,
        env.action_space,
        env=None,
        n_sampled_goal=0,
        compute_reward=buf.compute_reward,
    )
    buf2.add_episode({**ep, "achieved_goal": np.repeat(ag2[None], 11, 0)})
    assert np.all(buf2.sample(8).rewards.numpy() == -1)
    base.set_task("A1")
    assert np.all(buf2.sample(8).rewards.numpy() == 0)


def test_per_cube_reward_is_the_replay_sampler_s_and_the_env_keeps_the_paper_s() -> None:
    method = methods.make_method("tatd_her", {**TINY_HER, "stages": ["A2"], "reward": "per_cube"})
    model, _ = method.build("A2", BUDGET, seed=0, workdir=None)  # type: ignore[attr-defined]
    goal = np.zeros((1, 6))
    cube1_placed = np.array([[0.002, 0, 0, 0.2, 0, 0]])
    assert model.replay_buffer.compute_reward(cube1_placed, goal).tolist() == [-0.5]
    model.get_env().env_method("set_task", "A1")  # under the env's current task
    assert model.replay_buffer.compute_reward(cube1_placed, goal).tolist() == [0.0]
    assert model.get_env().env_method("compute_reward", cube1_placed, goal, None)[0].tolist() == [0.0]
    model.get_env().env_method("set_task", "A2")  # the env's own reward stays the paper's eq. (6)
    assert model.get_env().env_method("compute_reward", cube1_placed, goal, None)[0].tolist() == [-1.0]
    with pytest.raises(ValueError, match="reward applies to the two-cube tasks only"):
        methods.make_method("her", {**TINY_HER, "reward": "per_cube"}).train("FetchPush-v4", BUDGET, 0)
    with pytest.raises(ValueError, match="reward must be one of 'sparse', 'per_cube', got 'dense'"):
        methods.make_method("her", {"reward": "dense"})  # refused where the config is made, before training


def test_q_filter_keeps_exactly_the_better_demo_samples() -> None:
    method = methods.make_method("overcoming", TINY["overcoming"])
    model, _ = method.build("T", BUDGET, seed=0, workdir=None)  # type: ignore[attr-defined]
    demo = model.demo_buffer.sample(64)
    obs, a_demo = demo.observations, demo.actions
    with th.no_grad():
        pi = model.actor(obs)
        a_demo = th.where(th.arange(64)[:, None] % 2 == 0, pi, a_demo)  # half the rows: demo == policy
        q_demo = model.critic(obs, a_demo)[0]
        q_pi = model.critic.q1_forward(obs, pi)
    loss, mask = model.bc_loss(pi, a_demo, q_demo, q_pi)
    expected = (q_demo > q_pi).float()
    assert th.equal(mask, expected)
    assert mask[::2].sum() == 0  # a demo action equal to the policy's is never "better"
    want = sum(float(((pi[i] - a_demo[i]) ** 2).sum()) for i in range(64) if expected[i])
    assert float(loss) == pytest.approx(want, rel=1e-5)
    # known values: only the first demo action is valued above the policy's, so only it is cloned
    pi = th.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.0]])
    a_demo = th.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    q_demo, q_pi = th.tensor([[-1.0], [-2.0], [-3.0]]), th.tensor([[-2.0], [-2.0], [-1.0]])
    loss, mask = model.bc_loss(pi, a_demo, q_demo, q_pi)
    assert mask.flatten().tolist() == [1.0, 0.0, 0.0] and float(loss) == pytest.approx(1.0)
    model.q_filter = False  # without the filter every demo sample is cloned
    loss, mask = model.bc_loss(pi, a_demo, q_demo, q_pi)
    assert mask.flatten().tolist() == [1.0, 1.0, 1.0] and float(loss) == pytest.approx(1.0 + 1.0 + 0.25)


def test_unknown_method_or_setting_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        methods.make_method("nope")
    with pytest.raises(ValueError, match=r"unknown setting.*n_env"):
        methods.make_method("her", {"n_env": 3})
    with pytest.raises(ValueError, match="'her_k' must be an integer"):
        methods.make_method("her", {"her_k": "four"})
    with pytest.raises(ValueError, match="unknown curriculum stage"):
        methods.make_method("tatd_her", {"stages": ["A1", "B"]}).train("T", BUDGET, 0)


NAN, INF = float("nan"), float("inf")
BAD_SETTINGS: dict[type, dict[str, list]] = {
    methods.HerConfig: {
        "n_envs": [0, -1],
        "episodes_per_env": [0],
        "gradient_steps": [0],
        "batch_per_env": [0, -256],
        "buffer_size": [0, -1],
        "gamma": [-0.1, 1.0, NAN],
        "tau": [0.0, 1.5],
        "polyak_per_cycle": [1],
        "actor_lr": [-1.0, 0.0, INF, NAN],
        "critic_lr": [-1e-3],
        "action_l2": [-1.0],
        "clip_target": ["yes"],
        "random_eps": [-0.1, 1.1],
        "noise_eps": [-0.2],
        "her_k": [-1],
        "norm_eps": [0.0],
        "norm_clip": [-5.0],
        "bf16": [0],
        "shaping_scale": [-1.0],
        "stages": [[], ["B"], ["A1", "A1"]],
        "delta_start": [0.0, -0.05, 0.001],  # 0.001: below delta_end (0.005)
        "delta_end": [0.0, -0.005, 0.01],  # 0.01: above delta_start (0.005)
        "anneal_fraction": [-0.5, 1.5],
        "delta_rule": ["cosine"],
        "delta_level": [0.0, 1.5],
        "delta_rungs": [0],
        "delta_window": [0, -4],
        "delta_back_level": [0.0, 1.5, 0.5],  # 0.5: under the default "linear" rule
        "delta_hold_level": [0.0, 1.5, 0.9],  # 0.9: under the default "linear" rule
        "delta_hold_steps": [-1, 0.5, 300],  # 300: without delta_hold_level
        "delta_final_train": [0.0, -0.001, 0.005],  # 0.005: not below delta_end's default
        "stage_shares": [[1.0, 2.0], [0.0], [-1.0]],  # [1.0, 2.0]: two shares for one stage
        "converge_threshold": [0.0, 1.5],
        "demos": [-1],
        "demo_batch": [0],
        "bc_lambda1": [-1.0],
        "bc_lambda2": [-1.0],
        "q_filter": ["no"],
        "placed_start": [-0.1, 1.5],
        "grasped_start": [-0.1, 1.5],
        "handover_start": [-0.1, 1.5],
        "air_target": [-0.1, 1.5],
        "placed_cube": ["cube2"],
        "reward": ["dense"],
        "relabel": ["all"],
        "layout": ["random"],
        "swap_cubes": [-0.1, 1.5],
        "goal_norm": ["batch"],
        "twin_critics": [1],
        "twin_target": ["max", "mean"],  # "mean": without twin_critics
        "target_noise": [-0.2],
        "target_noise_clip": [0.0, -0.5],
        "explore_delta": [1],
        "random_keeps_grip": ["yes"],
        "hold_air": [-0.1, 1.5],
        "greedy_share": [-0.1, 1.5],
        "relay_share": [-0.1, 1.5],
        "action_l2_final": [-0.1],
        "air_ramp": [-1, 0.5],
        "air_ramp_start": [0.01, 0.5],
        "air_relabel": [-0.1, 1.5],
        "twin_delta": [1, True],  # True: without twin_target "mean"
        "reward_delta": [1],
        "reward_delta_final": [1, True],  # True: without reward_delta
        "smooth_delta": [1, True],  # True: without target_noise
        "init_from": [" runs/a1/state", 3],
        "init_keeps_delta": [1, True],  # True: without init_from
        "stage_snapshots": ["true"],
    },
    methods.REGISTRY["ppo"].Config: {
        "n_envs": [0],
        "episodes_per_env": [0],
        "batch_size": [1, 0],
        "n_epochs": [0],
        "learning_rate": [-3e-4, 0.0, NAN],
        "gamma": [1.0, -0.5],
        "gae_lambda": [1.5, -0.1],
        "clip_range": [0.0],
        "ent_coef": [-0.01],
        "norm_eps": [0.0],
    },
}
"""Out-of-range values of every setting of every method config: a field added without an entry here (and
the check that refuses its entry) fails the tests below."""
METHOD_OF = {methods.HerConfig: "her", methods.REGISTRY["ppo"].Config: "ppo"}
BAD_CASES = [(cfg, field, v) for cfg, table in BAD_SETTINGS.items() for field, bad in table.items() for v in bad]


def test_every_method_config_is_in_the_bad_settings_table() -> None:
    configs = {cls.Config for cls in methods.REGISTRY.values()}
    assert configs == set(BAD_SETTINGS) == set(METHOD_OF)
    for config, table in BAD_SETTINGS.items():
        assert list(table) == [f.name for f in dataclasses.fields(config)], config.__name__
        assert all(table.values())


@pytest.mark.parametrize(
    ("config", "field", "value"), BAD_CASES, ids=[f"{c.__name__}.{f}={v!r}" for c, f, v in BAD_CASES]
)
def test_every_setting_out_of_range_is_refused_in_one_line_naming_it(config: type, field: str, value: object) -> None:
    name = METHOD_OF[config]
    with pytest.raises(ValueError) as made:
        methods.make_method(name, {field: value})  # as `tatd train --set` and a protocol's [methods.NAME]
    message = str(made.value)
    assert message.startswith(f"method {name!r}: ") and field in message and "\n" not in message
    with pytest.raises(ValueError, match=field):  # the config checks itself, past the overrides' type checks
        config(**{field: tuple(value) if isinstance(value, list) else value})


def test_the_config_is_its_concerns_settings_each_checking_its_own_fields() -> None:
    """HerConfig is one settings class per concern, their fields apart (a protocol key names one concern),
    and each concern refuses its own bad values when made alone."""
    from methods.her_family import CONCERNS
    from methods.settings import CurriculumSettings, DemoSettings, LeverSettings, RunSettings, field_names

    names = [name for concern in CONCERNS for name in field_names(concern)]
    assert len(names) == len(set(names)) and names == [f.name for f in dataclasses.fields(methods.HerConfig)]
    for concern in CONCERNS:  # every field's bad values are refused by the concern that declares it
        for field in field_names(concern):
            value = BAD_SETTINGS[methods.HerConfig][field][0]
            with pytest.raises(ValueError, match=field):
                concern(**{field: tuple(value) if isinstance(value, list) else value})  # type: ignore[arg-type]
    assert set(methods.HerConfig.SET_ONLY) >= {*field_names(LeverSettings), *field_names(RunSettings)}
    assert not set(methods.HerConfig.SET_ONLY) & {*field_names(DemoSettings), "stages", "delta_start"}
    assert CurriculumSettings().delta_rule == methods.HerConfig().delta_rule == "linear"


def test_settings_at_the_ends_of_their_ranges_are_accepted() -> None:
    edges = {
        "her_k": 0,
        "gamma": 0.0,
        "tau": 1.0,
        "random_eps": 1.0,
        "noise_eps": 0.0,
        "action_l2": 0.0,
        "demos": 0,
        "anneal_fraction": 0.0,
        "converge_threshold": 1.0,
        "placed_start": 1.0,
        "stages": ["A1", "A2", "T"],
        "stage_shares": [1, 2, 3],
        "delta_start": 0.05,
    }
    for field, value in edges.items():  # accepted as given, neither clamped nor replaced
        got = getattr(methods.make_method("tatd_her", {field: value}).config, field)
        assert (list(got) if isinstance(value, list) else got) == value, field
    ppo_edges = {"batch_size": 2, "gae_lambda": 1.0, "gamma": 0.0, "ent_coef": 0.0}
    ppo = methods.make_method("ppo", ppo_edges).config
    assert {field: getattr(ppo, field) for field in ppo_edges} == ppo_edges


def _toml(value: object) -> str:
    return json.dumps(value) if isinstance(value, list | str) else str(value).lower()


def test_bad_settings_fail_tatd_train_and_a_protocol_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from protocols.cli import main
    from protocols.spec import ProtocolError, load_protocol, registry_checker

    out = tmp_path / "run"
    for config, field, value in BAD_CASES:
        name = METHOD_OF[config]
        assert main(["train", name, "--steps", "300", f"--set={field}={_toml(value)}", "--out", str(out)]) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and captured.err.startswith(f"tatd train: error: method {name!r}: ")
        assert captured.err.count("\n") == 1 and field in captured.err  # one line, no progress bar
        assert not out.exists()
        protocol = tmp_path / "p.toml"
        protocol.write_text(
            f'name = "p"\nseeds = [0]\n[budget]\ntotal_steps = 300\n[methods.{name}]\n{field} = {_toml(value)}\n'
        )
        with pytest.raises(ProtocolError, match=f"{protocol}: methods.{name}: method {name!r}: .*{field}"):
            load_protocol(protocol, registry_checker("methods"))
    assert main(["run", str(protocol), "--out", str(out)]) == 2  # `tatd run` checks its methods at load time
    assert f"methods.{name}: method {name!r}:" in capsys.readouterr().err and not out.exists()


def _reference_update(model, data, gamma: float) -> dict[str, th.Tensor]:
    """HER's update written with SB3's own module forwards (fp32): the math the fast path must keep. With
    two critics, TD3's clipped double Q as SB3's ``TD3.train`` writes it, the loss averaged where SB3 sums
    (under Adam the same steps but for its eps)."""
    import torch.nn.functional as F

    with th.no_grad():
        next_q = th.cat(model.critic_target(data.next_observations, model.actor_target(data.next_observations)), 1)
        next_q = next_q.min(dim=1, keepdim=True).values
        target = (data.rewards + (1 - data.dones) * gamma * next_q).clamp(-1 / (1 - gamma), 0)
    qs = model.critic(data.observations, data.actions)
    critic_loss = cast(th.Tensor, sum(F.mse_loss(q, target) for q in qs) / len(qs))
    model.critic.optimizer.zero_grad()
    critic_loss.backward()
    model.critic.optimizer.step()
    pi = model.actor(data.observations)
    actor_loss = -model.critic.q1_forward(data.observations, pi).mean() + model.action_l2 * pi.pow(2).mean()
    model.actor.optimizer.zero_grad()
    actor_loss.backward()
    model.actor.optimizer.step()
    return {"critic": critic_loss.detach(), "actor": actor_loss.detach()}


@pytest.mark.parametrize(("bf16", "twin"), [(False, False), (True, False), (False, True), (True, True)])
def test_fast_update_matches_the_reference_math(bf16: bool, twin: bool) -> None:
    import copy

    from methods.core import Batch

    method = methods.make_method("her", {**TINY_HER, "bf16": bf16, "twin_critics": twin})
    method.train("T", Budget(300, 300), 0)
    model = method.model  # type: ignore[attr-defined]
    model.bf16 = bf16  # the autocast path itself, also on a CPU whose trials run it in fp32 (native_bf16)
    assert len(model.critic.q_networks) == len(model.critic_target.q_networks) == (2 if twin else 1)
    data = model.replay_buffer.sample(256)
    ext = model._ext
    batch = Batch(ext(data.observations), ext(data.next_observations), data.actions, data.rewards, data.dones)
    state = copy.deepcopy(model.policy.state_dict())
    opt_state = [copy.deepcopy(o.state_dict()) for o in (model.actor.optimizer, model.critic.optimizer)]
    fast = model.update(batch)
    fast_params = model.policy.parameters_to_vector()
    model.policy.load_state_dict(state)
    for opt, st in zip((model.actor.optimizer, model.critic.optimizer), opt_state, strict=True):
        opt.load_state_dict(st)
    ref = _reference_update(model, data, model.gamma)
    ref_params = model.policy.parameters_to_vector()
    tol: dict[str, Any] = {"rel": 2e-2, "abs": 2e-3} if bf16 else {"rel": 1e-5, "abs": 1e-6}
    assert fast["critic_loss"] == pytest.approx(float(ref["critic"]), **tol)
    assert fast["actor_loss"] == pytest.approx(float(ref["actor"]), **tol)
    before = state_vector(state, model)
    if bf16:  # Adam normalises each step, so compare the direction of the whole update
        d_fast, d_ref = fast_params - before, ref_params - before
        cosine = float(d_fast @ d_ref / (np.linalg.norm(d_fast) * np.linalg.norm(d_ref)))
        assert cosine > 0.95
    else:
        np.testing.assert_allclose(fast_params, ref_params, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    ("flags", "native"),
    [("fpu sse avx2 avx512f avx512bw", False), ("fpu avx512f amx_bf16 amx_tile", True), ("avx512_bf16", True)],
)
def test_native_bf16_reads_the_cpu_flags(flags: str, native: bool) -> None:
    from methods.core import native_bf16

    assert native_bf16(f"processor\t: 0\nmodel name\t: Xeon\nflags\t\t: {flags}\n") is native
    assert native_bf16("processor\t: 0\n") is False  # no flags line (not Linux's x86 cpuinfo): fp32


@pytest.mark.parametrize(("setting", "native"), [(True, True), (True, False), (False, True)])
def test_the_bf16_setting_runs_in_bf16_only_where_the_cpu_computes_it(
    monkeypatch: pytest.MonkeyPatch, setting: bool, native: bool
) -> None:
    import methods.her_family

    monkeypatch.setattr(methods.her_family, "native_bf16", lambda: native)
    method = methods.make_method("her", {**TINY_HER, "bf16": setting})
    model, _ = method.build("T", Budget(300, 300), 0, None)  # type: ignore[attr-defined]
    assert model.bf16 is (setting and native)


def test_twin_critics_regress_on_the_smaller_or_mean_target_value_and_smoothing_stays_in_its_clip() -> None:
    from methods.core import Batch

    def last_layer(net: th.nn.Sequential) -> th.nn.Linear:
        return [m for m in net if isinstance(m, th.nn.Linear)][-1]

    for twin, combine, expected in ((False, "min", -1.0), (True, "min", -3.0), (True, "mean", -2.0)):
        method = methods.make_method("her", {**TINY_HER, "twin_critics": twin, "twin_target": combine})
        method.train("T", Budget(300, 300), 0)
        model = method.model  # type: ignore[attr-defined]
        for net, value in zip(model.critic_target.q_networks, (-1.0, -3.0), strict=False):
            with th.no_grad():  # constant target critics: Q'(s', a') = -1 and -3
                last_layer(net).weight.zero_()
                last_layer(net).bias.fill_(value)
        data = model.replay_buffer.sample(64)
        batch = Batch(
            model._ext(data.observations), model._ext(data.next_observations), data.actions, data.rewards, data.dones
        )
        want = (data.rewards + (1 - data.dones) * model.gamma * expected).clamp(-1 / (1 - model.gamma), 0)
        th.testing.assert_close(model.critic_target_value(batch), want)
        before = [p.detach().clone() for p in model.critic.parameters()]
        model.update(batch)  # every critic learns
        moved = [not th.equal(b, p) for b, p in zip(before, model.critic.parameters(), strict=True)]
        assert all(moved)

    smooth = methods.make_method("her", {**TINY_HER, "target_noise": 1.0, "target_noise_clip": 0.1})
    smooth.train("T", Budget(300, 300), 0)
    model = smooth.model  # type: ignore[attr-defined]
    data = model.replay_buffer.sample(256)
    batch = Batch(
        model._ext(data.observations), model._ext(data.next_observations), data.actions, data.rewards, data.dones
    )
    with th.no_grad():  # target actions near the bounds, so the clamp to [-1, 1] is reached
        last_layer(model.actor_target.mu).bias.copy_(th.tensor([3.0, -3.0, 0.0, 0.0]))
        plain = model._run(model.actor_target.mu, batch.next_obs)
        th.manual_seed(7)
        noisy = model.target_action(batch.next_obs)
        th.manual_seed(7)
        want = (plain + (th.randn_like(plain) * 1.0).clamp(-0.1, 0.1)).clamp(-1.0, 1.0)
    th.testing.assert_close(noisy, want)
    assert float((noisy - plain).abs().max()) <= 0.1 + 1e-6 and float(noisy.abs().max()) <= 1.0
    assert float(plain[:, 0].min()) > 0.99 and float(noisy[:, 0].max()) == 1.0  # clamped at the bound
    th.manual_seed(7)  # the critic's target is made from the smoothed action
    target = model.critic_target_value(batch)
    with th.no_grad():
        next_q = model._run(model.critic_target.q_networks[0], th.cat([batch.next_obs, want], 1))
        expected = (batch.rewards + (1 - batch.dones) * model.gamma * next_q).clamp(-1 / (1 - model.gamma), 0)
    th.testing.assert_close(target, expected)
    model.target_policy_noise = 0.0
    th.testing.assert_close(model.target_action(batch.next_obs), plain)


def state_vector(state: dict, model) -> np.ndarray:
    params = dict(model.policy.named_parameters())
    return np.concatenate([state[k].numpy().ravel() for k in params])


def test_tatd_train_is_a_one_trial_protocol_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`tatd train` writes the trial `tatd run` writes for the same settings: the same id, folder, files,
    evaluation seeds and provenance, so a rerun resumes and `tatd run` finds it done."""
    from envs import seeds
    from protocols import store
    from protocols.cli import main

    tiny = [f"--set={k}={v}" for k, v in TINY_HER.items()]
    args = ["train", "tatd_her", "--task", "A1", "--set", "stages=['A1']", *tiny, "--steps", "300"]
    args += ["--eval-interval", "150", "--eval-episodes", "2", "--out", str(tmp_path)]
    assert main(args) == 0
    assert "tatd_her on A1: success" in capsys.readouterr().out
    folder = tmp_path / "tatd_her" / "seed-0"
    assert {p.name for p in folder.iterdir()} >= {store.TRIAL_FILE, store.EVALS_FILE, store.LOG_FILE, "policy.pt"}
    record = json.loads((folder / store.TRIAL_FILE).read_text())
    assert record["status"] == "done" and record["protocol"] == "train" and record["git_commit"]
    assert record["trial"]["eval_seed"] == seeds.PROTOCOL_EVAL and record["settings"]["config"]["stages"] == ["A1"]
    rows = store.read_evals(folder / store.EVALS_FILE)
    assert [r["step"] for r in rows] == ["150", "300"] and {r["stage"] for r in rows} == {"A1"}
    SB3Policy.load(folder / "policy.pt").act(_obs())

    protocol = tmp_path / "same.toml"  # the protocol file of the same settings
    settings = "\n".join(f"{k} = {v}" for k, v in TINY_HER.items())
    protocol.write_text(
        'name = "mine"\ntask = "A1"\nseeds = [0]\n[budget]\ntotal_steps = 300\n'
        '[eval]\ninterval = 150\nepisodes = 2\ntask = "A1"\n'
        f'[methods.tatd_her]\nstages = ["A1"]\n{settings}\n'
    )
    assert main(["run", str(protocol), "--out", str(tmp_path)]) == 0
    assert "0 done, 1 already done" in capsys.readouterr().out
    assert main(args) == 0  # and a rerun of the same command trains nothing again
    assert "1 trials, 1 already done, 0 to run" in capsys.readouterr().out
    assert main(["train", "nope", "--steps", "10"]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        (["--env", "NoSuchEnv-v0"], "--env: unknown task or env id 'NoSuchEnv-v0'"),
        (["--task", "Q"], "--task: unknown task or env id 'Q'"),
        (["--eval-task", "FetchPush-v9"], "--eval-task: unknown task or env id 'FetchPush-v9'"),
        (["--steps", "-5"], "--steps must be >= 1, got -5"),
        (["--steps", "0"], "--steps must be >= 1, got 0"),
        (["--eval-interval", "0"], "--eval-interval must be >= 1, got 0"),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
        (["--seed", "-1"], "--seed: training seeds must lie in [0, 10000), got [-1]"),
    ],
)
def test_tatd_train_refuses_bad_arguments_in_one_line_before_anything_runs(
    args: list[str], problem: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from protocols.cli import main

    out = tmp_path / "run"
    assert main(["train", "her", "--steps", "100", *args, "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith(f"tatd train: error: {problem}")
    assert captured.err.count("\n") == 1  # no progress bar, no traceback
    assert not out.exists()


def test_a_budget_is_rounded_up_to_whole_cycles_and_tatd_train_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from protocols.cli import main

    assert methods.make_method("her").cycle_steps("T") == 2 * 150 * 8  # the defaults: --steps 100 trains 2400
    assert methods.make_method("her").cycle_steps("FetchPush-v4") == 2 * 50 * 8
    assert methods.make_method("ppo").cycle_steps("A1") == 2 * 150 * 8
    for name in ("her", "ppo"):  # what a method says its cycle is, is what it trains
        method = methods.make_method(name, {**TINY[name], "n_envs": 2})
        method.train("T", Budget(100, 1_000), 0)
        assert method.model.num_timesteps == method.cycle_steps("T") == 300  # type: ignore[attr-defined]
    tiny = [f"--set={k}={v}" for k, v in TINY_HER.items()]
    args = ["train", "her", *tiny, "--eval-interval", "150", "--eval-episodes", "1"]
    assert main([*args, "--steps", "100", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "her: --steps 100 is rounded up to whole cycles of 150 steps: 150 steps\n" in out
    assert "after 150 steps" in out
    import pandas as pd

    # the interval is the budget's when longer than it; its checkpoint falls in the run's last cycle, so the run's
    # end scores it, after that cycle's updates: one row, the whole cycle's
    assert pd.read_csv(tmp_path / "her" / "seed-0" / "evals.csv")["step"].tolist() == [150]
    assert main([*args, "--steps", "300", "--out", str(tmp_path / "b")]) == 0
    assert "rounded up" not in capsys.readouterr().out  # a whole number of cycles: nothing to say


@pytest.fixture
def torch_threads_seen(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[int]]:
    """torch's thread count at the start of every ``learn`` of a method (after it built its model)."""
    from methods.callbacks import CurriculumCallback

    seen: list[int] = []
    start = CurriculumCallback._on_training_start

    def record(self: CurriculumCallback) -> None:
        seen.append(th.get_num_threads())
        start(self)

    monkeypatch.setattr(CurriculumCallback, "_on_training_start", record)
    before = th.get_num_threads()
    yield seen
    th.set_num_threads(before)


@pytest.mark.parametrize("name", ["her", "ppo"])
def test_a_trial_trains_with_the_runner_s_threads(name: str, tmp_path: Path, torch_threads_seen: list[int]) -> None:
    """`tatd run --threads 2` gives each trial 2 torch threads (and cores / 2 trials at once): the method
    must not set them back to a count of its own."""
    from protocols.spec import load_protocol
    from protocols.trials import expand
    from protocols.worker import Job, run_trial

    trial = next(t for t in expand(load_protocol("smoke")) if t.method == name)
    trial = dataclasses.replace(trial, total_steps=150, stage_steps={}, eval_episodes=1)
    th.set_num_threads(1)
    assert run_trial(Job(trial=trial, folder=str(tmp_path), threads=2)) == "done"
    assert torch_threads_seen == [2]


def test_tatd_train_trains_with_its_threads(tmp_path: Path) -> None:
    """`tatd train --threads 2` is the runner's `--threads 2` (whose trials train with them, tested above)."""
    from protocols.cli import main

    tiny = [f"--set={k}={v}" for k, v in TINY_HER.items()]
    args = ["train", "her", *tiny, "--steps", "150", "--eval-episodes", "1", "--out", str(tmp_path)]
    assert main([*args, "--threads", "2"]) == 0
    assert json.loads((tmp_path / "her" / "seed-0" / "trial.json").read_text())["threads"] == 2
    assert main([*args, "--threads", "0"]) == 2


def test_torch_threads_is_no_setting_and_committed_trial_ids_keep_it() -> None:
    from protocols.trials import resolved_config

    for name in ("her", "ppo"):
        with pytest.raises(ValueError, match=f"method '{name}': setting 'torch_threads' was removed: .*--threads"):
            methods.make_method(name, {"torch_threads": 2})
        assert "torch_threads" not in {f.name for f in dataclasses.fields(methods.REGISTRY[name].Config)}
        assert resolved_config(name, {})["torch_threads"] == 1  # in every committed trial's settings, so its id
