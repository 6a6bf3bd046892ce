"""`tatd bench train` measures the right things: its compute-limit loop does the core's update math, and the
fast float32 buffer samples exactly what SB3's scan-every-time sampler would."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

import envs
import methods
from methods.base import Budget
from methods.buffer import CurriculumHerBuffer
from protocols.bench import LimitLoop


@pytest.mark.parametrize("bf16", [False, True])
def test_limit_loop_does_the_math_of_one_core_update(bf16: bool) -> None:
    """fp32, and the core's bf16 (hidden layers under autocast, fp32 output layers): the same numbers."""
    method = methods.make_method(
        "her", {"n_envs": 1, "episodes_per_env": 1, "gradient_steps": 2, "batch_per_env": 32, "bf16": bf16}
    )
    model, _ = method.build("T", Budget(300, 300), 0, None)  # type: ignore[attr-defined]
    model.bf16 = bf16  # the autocast path itself, also on a CPU whose trials run it in fp32 (native_bf16)
    model.learn(300)  # optimiser states and normaliser statistics that are not the initial ones
    batch = model.sample_batch(256)
    loop = LimitLoop.from_model(model, bf16=bf16, fp32_heads=True)
    critic_loss, actor_loss = loop.step(batch.obs, batch.next_obs, batch.actions, batch.rewards, batch.dones)
    stats = model.update(batch)
    assert stats["critic_loss"] == pytest.approx(float(critic_loss), rel=1e-6)
    assert stats["actor_loss"] == pytest.approx(float(actor_loss), rel=1e-6)
    loop.polyak()
    model._polyak()
    pairs = [
        (loop.actor, model.actor.mu),
        (loop.critic, model.critic.q_networks[0]),
        (loop.actor_target, model.actor_target.mu),
        (loop.critic_target, model.critic_target.q_networks[0]),
    ]
    for mine, theirs in pairs:
        for a, b in zip(mine.parameters(), theirs.parameters(), strict=True):
            th.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def _scan_sample(buf: CurriculumHerBuffer, batch_size: int) -> DictReplayBufferSamples:
    """The sampler before the speed-up (SB3's scan of ``ep_length > 0`` over the whole array per sample)."""
    is_valid = buf.ep_length > 0
    sampled = np.random.choice(np.flatnonzero(is_valid), size=batch_size, replace=True)
    batch_idx, env_idx = np.unravel_index(sampled, is_valid.shape)
    obs = {k: v[batch_idx, env_idx] for k, v in buf.observations.items()}
    next_obs = {k: v[batch_idx, env_idx] for k, v in buf.next_observations.items()}
    n_virtual = int(buf.her_ratio * batch_size)
    goals = obs["desired_goal"].copy()
    goals[:n_virtual] = buf._sample_goals(batch_idx[:n_virtual], env_idx[:n_virtual])
    obs["desired_goal"] = next_obs["desired_goal"] = goals
    rewards = buf._reward(next_obs["achieved_goal"], goals)
    dones = buf.dones[batch_idx, env_idx] * (1 - buf.timeouts[batch_idx, env_idx])
    return DictReplayBufferSamples(
        observations={k: th.tensor(v) for k, v in obs.items()},
        actions=th.tensor(buf.actions[batch_idx, env_idx]),
        next_observations={k: th.tensor(v) for k, v in next_obs.items()},
        dones=th.tensor(dones).reshape(-1, 1),
        rewards=th.tensor(rewards.reshape(-1, 1)),
    )


def test_float32_buffer_samples_what_the_scanning_sampler_samples() -> None:
    env = envs.make_env("T")
    base = env.unwrapped
    n_envs, rng = 3, np.random.default_rng(0)
    buf = CurriculumHerBuffer(
        300 * n_envs,
        env.observation_space,
        env.action_space,
        env=None,
        n_envs=n_envs,
        compute_reward=lambda ag, g: base.compute_reward(ag, g, None),  # type: ignore[attr-defined]
    )
    assert all(v.dtype == np.float32 for v in (*buf.observations.values(), *buf.next_observations.values()))
    shapes = {k: (n_envs, *s.shape) for k, s in env.observation_space.spaces.items()}  # type: ignore[attr-defined]
    stored = []
    for step in range(800):  # episodes of different lengths per env; the buffer wraps around
        obs = {k: rng.normal(size=s) for k, s in shapes.items()}
        nxt = {k: rng.normal(size=s) for k, s in shapes.items()}
        nxt["achieved_goal"] = obs["desired_goal"] + rng.normal(size=shapes["desired_goal"]) * 0.003  # some successes
        done = np.array([(step + 1) % (37 + 5 * e) == 0 for e in range(n_envs)])
        infos = [{"TimeLimit.truncated": bool(d)} for d in done]
        buf.add(obs, nxt, rng.uniform(-1, 1, (n_envs, 4)).astype(np.float32), -np.ones(n_envs), done, infos)
        stored.append(obs["observation"])
        if step in (60, 250, 799):
            for batch_size in (5, 256):
                np.random.seed(step)
                fast = buf.sample(batch_size)
                np.random.seed(step)
                ref = _scan_sample(buf, batch_size)
                for name in ("actions", "dones", "rewards"):
                    assert th.equal(getattr(fast, name), getattr(ref, name)), name
                for name in ("observations", "next_observations"):
                    for key, value in getattr(ref, name).items():
                        assert th.equal(getattr(fast, name)[key], value), (name, key)
            assert 0 < float((fast.rewards == 0).float().mean()) < 1  # both outcomes are exercised
    assert buf.full
    row = 799 % buf.buffer_size  # float32 round trip of the last stored row
    np.testing.assert_array_equal(buf.observations["observation"][row], stored[-1].astype(np.float32))


def test_tatd_bench_train_is_registered() -> None:
    from protocols.cli import build_parser

    args = build_parser().parse_args(["bench", "train", "--seconds", "60", "--n-envs", "2", "--no-packing"])
    assert args.func.__name__ == "bench_train" and args.seconds == 60 and args.n_envs == 2 and args.no_packing


@pytest.mark.parametrize(("native", "precision"), [(True, "bf16, fp32 heads"), (False, "fp32")])
def test_bench_sets_the_suite_beside_the_limit_at_the_precision_the_core_runs(
    monkeypatch: pytest.MonkeyPatch, native: bool, precision: str
) -> None:
    """On a CPU without native bf16 the core trains in fp32, so its limit row is the fp32 loop, not bf16's."""
    import methods.her_family
    from protocols.bench import core_variant, suite_model

    monkeypatch.setattr(methods.her_family, "native_bf16", lambda: native)
    threads = th.get_num_threads()
    try:
        model = suite_model(1, 0, 1, {"bf16": True})
        model.env.close()
    finally:
        th.set_num_threads(threads)  # suite_model sets the caller's thread count, as the bench's caller
    assert core_variant(2048, model.bf16) == (2048, precision, True)


@pytest.mark.parametrize(
    ("core_bf16", "precision", "ratio"), [(True, "bf16, fp32 heads", "2.00"), (False, "fp32", "1.00")]
)
def test_bench_report_divides_by_the_limit_of_the_cores_precision(
    capsys: pytest.CaptureFixture[str], core_bf16: bool, precision: str, ratio: str
) -> None:
    """The report's ratio at the core's precision takes that variant's limit (fp32 10 ms, bf16 5 ms here)."""
    import argparse

    from protocols.bench import LIMIT_COLUMNS, SPLIT, report

    limit = {(b, *column): 0.02 for b in (256, 2048) for column in LIMIT_COLUMNS}
    limit[(2048, "fp32", True)], limit[(2048, "bf16, fp32 heads", True)] = 0.010, 0.005
    row = {"grad_step": 0.02, "update_step": 0.01, "update_call": 0.01, "total": 6.0, **dict.fromkeys(SPLIT, 1.0)}
    best = {"SB3 stock": row, "suite core": row, "suite fp32": row}
    args = argparse.Namespace(n_envs=8, threads=1, json=None)
    report(args, 2, limit, best, {}, {}, {"setup": 1.0}, core_bf16=core_bf16)
    found = re.search(r"suite/limit at the core's precision \((.+), p25\) +([\d.]+)x", capsys.readouterr().out)
    assert found is not None and found.groups() == (precision, ratio)
