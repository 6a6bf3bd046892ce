"""``tatd bench train``: training speed of the DDPG+HER core against SB3's stock path and the compute limit.

All rows are measured in one process, in interleaved rounds, and each row keeps its best round, so the
ratios hold on a machine shared with other jobs (absolute numbers do not). Rows:

- **limit**: the fastest plain torch loop doing exactly one update's math of the shared network (3x256 ReLU,
  tanh actor: critic forward/backward, actor forward/backward through the critic, two Adam steps, polyak
  once per block of steps) on tensors already in memory, at batch 256 and 256*W, fp32 and bf16 autocast,
  with torch's default (for-loop) and fused Adam;
- **stock**: SB3's ``DDPG("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, ...)`` as a user
  writes it, with the same network, batch and schedule, on ``TwoCube-T-v0``;
- **suite**: the suite's core (``methods.make_method("her")``) with the same env and settings.

Times are split with timers wrapped around the calls (buffer sampling, reward recomputation, normalisation,
update, collection). Peak memory with a full 1e6-transition buffer and the packing row (two 1-thread
trials side by side against one 2-thread trial) are measured in subprocesses.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

from protocols import store

ENV_ID = "TwoCube-T-v0"
HIDDEN = (256, 256, 256)


# -- the compute limit ------------------------------------------------------------------------------------
def mlp(n_in: int, n_out: int, tanh: bool = False) -> nn.Sequential:
    """The shared network as a plain ``nn.Sequential`` (the layout of SB3's actor ``mu`` and critic ``qf0``)."""
    layers: list[nn.Module] = []
    for n in HIDDEN:
        layers += [nn.Linear(n_in, n), nn.ReLU()]
        n_in = n
    layers.append(nn.Linear(n_in, n_out))
    if tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class LimitLoop:
    """One DDPG+HER update in plain torch on normalised features: the math of ``HerDDPG.update``
    (clipped target, action L2, separate learning rates) with no framework around it.

    :param bf16: run the update under bf16 autocast.
    :param fp32_heads: with ``bf16``, run the output layers in fp32 as the core does (Q-values near
        ``-1/(1-gamma)`` keep their resolution); without, the whole networks run under autocast.
    :param fused: fused Adam instead of torch's default for-loop Adam on the CPU.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        gamma: float,
        actor_lr: float = 1e-3,
        critic_lr: float = 1e-3,
        action_l2: float = 1.0,
        tau: float = 0.05,
        clip_target: bool = True,
        bf16: bool = False,
        fp32_heads: bool = False,
        fused: bool = False,
        seed: int = 0,
    ) -> None:
        th.manual_seed(seed)
        self.actor, self.critic = mlp(obs_dim, act_dim, tanh=True), mlp(obs_dim + act_dim, 1)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        for net in (self.actor_target, self.critic_target):
            net.requires_grad_(False)
        kw: dict[str, Any] = {"fused": True} if fused else {}
        self.actor_opt = th.optim.Adam(self.actor.parameters(), lr=actor_lr, **kw)
        self.critic_opt = th.optim.Adam(self.critic.parameters(), lr=critic_lr, **kw)
        self.gamma, self.action_l2, self.tau, self.clip_target = gamma, action_l2, tau, clip_target
        self.bf16, self.fp32_heads = bf16, fp32_heads
        self._heads = {id(net): (net[:-2], net[-2:]) for net in (self.actor, self.actor_target)}
        self._heads.update({id(net): (net[:-1], net[-1:]) for net in (self.critic, self.critic_target)})
        self._critic_params = list(self.critic.parameters())
        self._online: list[th.Tensor] = [*self.actor.parameters(), *self.critic.parameters()]
        self._target: list[th.Tensor] = [*self.actor_target.parameters(), *self.critic_target.parameters()]

    @classmethod
    def from_model(cls, model: Any, *, bf16: bool = False, fp32_heads: bool = False) -> LimitLoop:
        """A loop holding a copy of a ``HerDDPG``'s networks and optimiser states (to check the math)."""
        loop = cls(
            model.actor.mu[0].in_features,
            model.actor.mu[-2].out_features,
            gamma=model.gamma,
            actor_lr=model.actor_lr,
            critic_lr=model.critic_lr,
            action_l2=model.action_l2,
            tau=model.tau,
            clip_target=model.clip_target,
            bf16=bf16,
            fp32_heads=fp32_heads,
        )
        pairs = [
            (loop.actor, model.actor.mu),
            (loop.actor_target, model.actor_target.mu),
            (loop.critic, model.critic.q_networks[0]),
            (loop.critic_target, model.critic_target.q_networks[0]),
        ]
        for mine, theirs in pairs:
            mine.load_state_dict(theirs.state_dict())
        # deep copies: load_state_dict keeps the very tensors of the state it is given
        loop.actor_opt.load_state_dict(copy.deepcopy(model.actor.optimizer.state_dict()))
        loop.critic_opt.load_state_dict(copy.deepcopy(model.critic.optimizer.state_dict()))
        return loop

    def _run(self, net: nn.Sequential, x: th.Tensor) -> th.Tensor:
        if self.bf16 and self.fp32_heads:
            body, head = self._heads[id(net)]
            with th.autocast("cpu", dtype=th.bfloat16):
                h = body(x)
            return head(h.float())
        with th.autocast("cpu", dtype=th.bfloat16, enabled=self.bf16):
            return net(x).float()

    def step(
        self, obs: th.Tensor, next_obs: th.Tensor, actions: th.Tensor, rewards: th.Tensor, dones: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """One update; returns the (critic, actor) losses, detached."""
        run = self._run
        with th.no_grad():
            next_q = run(self.critic_target, th.cat([next_obs, run(self.actor_target, next_obs)], 1))
            target = rewards + (1 - dones) * self.gamma * next_q
            if self.clip_target:
                target = target.clamp(-1.0 / (1.0 - self.gamma), 0.0)
        q = run(self.critic, th.cat([obs, actions], 1))
        critic_loss = F.mse_loss(q, target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        for p in self._critic_params:
            p.requires_grad_(False)
        pi = run(self.actor, obs)
        actor_loss = -run(self.critic, th.cat([obs, pi], 1)).mean() + self.action_l2 * pi.pow(2).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        for p in self._critic_params:
            p.requires_grad_(True)
        return critic_loss.detach(), actor_loss.detach()

    @th.no_grad()
    def polyak(self) -> None:
        th._foreach_lerp_(self._target, self._online, self.tau)

    def parameters(self) -> list[th.Tensor]:
        return [*self.actor.parameters(), *self.critic.parameters()]


# -- timers around the calls of an SB3 model -------------------------------------------------------------
@dataclass
class Timers:
    """Seconds spent in wrapped calls since the last :meth:`reset`, and every call's duration (kept)."""

    totals: dict[str, float] = field(default_factory=dict)
    calls: dict[str, list[float]] = field(default_factory=dict)

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds = time.perf_counter() - start
                self.totals[name] = self.totals.get(name, 0.0) + seconds
                self.calls.setdefault(name, []).append(seconds)

        return timed

    def patch(self, obj: Any, attr: str, name: str) -> None:
        """Replace ``obj.attr`` (a method or callable) by a timed wrapper counted under ``name``."""
        setattr(obj, attr, self.wrap(name, getattr(obj, attr)))

    def reset(self) -> None:
        self.totals = {}

    def __getitem__(self, name: str) -> float:
        return self.totals.get(name, 0.0)


HEADS = "bf16, fp32 heads"
"""The core's precision with ``bf16=True``: hidden layers under bf16 autocast, output layers in fp32."""
Variant = tuple[int, str, bool]
"""A variant of the limit loop: (batch, precision, fused Adam)."""
LIMIT_COLUMNS: tuple[tuple[str, bool], ...] = (
    ("fp32", False),
    ("fp32", True),
    ("bf16", False),
    ("bf16", True),
    (HEADS, True),
)
CUT = 2
"""A packing trial still running at ``CUT`` times its window is cut there."""
QUANTILE = 25
"""Per-call times (limit steps, the suite's ``update`` calls) are compared at this percentile: calls of the
same length interleaved in time meet the same contention, so the same quantile of both is a fair ratio."""
SPLIT = ("sampling", "reward", "normalise", "update", "collection")


def core_variant(batch: int, core_bf16: bool) -> Variant:
    """The limit loop's variant that does the core's update at ``batch`` in the precision the core runs at
    (``core_bf16``: the built model's ``bf16``, which is False on a CPU without native bf16 whatever the
    setting; see :func:`methods.core.native_bf16`). The core's optimisers are always fused Adam."""
    return (batch, HEADS if core_bf16 else "fp32", True)


@dataclass
class Row:
    """An SB3 model trained cycle by cycle (``learn`` of one cycle's env steps) with its timers."""

    name: str
    model: Any
    cycle_steps: int
    gradient_steps: int
    timers: Timers
    split: Callable[[Timers, float], dict[str, float]]
    cycles: list[dict[str, float]] = field(default_factory=list)
    trains: list[dict[str, float]] = field(default_factory=list)

    def cycle(self, record: bool = True) -> None:
        """One training cycle: collection, then the gradient steps."""
        self.timers.reset()
        start = time.perf_counter()
        self.model.learn(self.cycle_steps, reset_num_timesteps=False)
        total = time.perf_counter() - start
        if record:
            split = self.split(self.timers, total)
            self.cycles.append({**split, "train": self.timers["train"], "total": total})
            self.trains.append({"train": self.timers["train"], "update": split["update"], "steps": self.gradient_steps})

    def train_only(self, steps: int) -> None:
        """``steps`` gradient steps with no collection (the buffer holds the warm-up cycle's episodes)."""
        self.timers.reset()
        self.model.train(steps, self.model.batch_size)
        split = self.split(self.timers, self.timers["train"])
        self.trains.append({"train": self.timers["train"], "update": split["update"], "steps": steps})

    def best(self) -> dict[str, float]:
        """The fastest recorded cycle (if any), with the time per step of the fastest train phase."""
        best = dict(min(self.cycles, key=lambda c: c["total"])) if self.cycles else {}
        fastest = min(self.trains, key=lambda c: c["train"] / c["steps"])
        best["grad_step"] = fastest["train"] / fastest["steps"]
        best["update_step"] = fastest["update"] / fastest["steps"]
        if "update_call" in self.timers.calls:
            best["update_call"] = float(np.percentile(self.timers.calls["update_call"], QUANTILE))
        return best


def horizon() -> int:
    import envs

    return envs.MAX_EPISODE_STEPS


def stock_path(n_envs: int, seed: int) -> Row:
    """SB3's DDPG + HerReplayBuffer as a user writes it, with the suite's network, batch and schedule."""
    from stable_baselines3 import DDPG, HerReplayBuffer
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.noise import NormalActionNoise

    import envs  # noqa: F401  (registers TwoCube-*-v0)
    from methods.base import without_temp_logs

    H = horizon()
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=seed)
    model = DDPG(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        buffer_size=1_000_000,
        learning_starts=0,
        batch_size=256 * n_envs,
        learning_rate=1e-3,
        tau=0.05,
        gamma=1.0 - 1.0 / H,
        train_freq=(2 * H, "step"),
        gradient_steps=40,
        action_noise=NormalActionNoise(np.zeros(4), 0.2 * np.ones(4)),
        policy_kwargs={"net_arch": list(HIDDEN), "activation_fn": nn.ReLU},
        seed=seed,
        device="cpu",
    )
    without_temp_logs(model)
    timers = Timers()
    timers.patch(model, "collect_rollouts", "collection")
    timers.patch(model, "train", "train")
    buf: Any = model.replay_buffer
    timers.patch(buf, "sample", "sample")
    timers.patch(buf.env, "env_method", "reward")  # compute_reward of relabelled samples

    def split(t: Timers, total: float) -> dict[str, float]:
        return {
            "sampling": t["sample"] - t["reward"],
            "reward": t["reward"],
            "normalise": 0.0,
            "update": t["train"] - t["sample"],
            "collection": t["collection"],
        }

    return Row("SB3 stock", model, 2 * H * n_envs, 40, timers, split)


def suite_model(n_envs: int, seed: int, threads: int, overrides: dict[str, Any] | None = None) -> Any:
    from methods import make_method
    from methods.base import Budget

    th.set_num_threads(threads)  # the caller's, as a trial's are the runner's: the method leaves them alone
    method = make_method("her", {"n_envs": n_envs, **(overrides or {})})
    model, _ = method.build("T", Budget(10**9, 10**9), seed, None)  # type: ignore[attr-defined]
    return model


def suite_path(n_envs: int, seed: int, threads: int, bf16: bool = True) -> Row:
    model = suite_model(n_envs, seed, threads, {"bf16": bf16})
    timers = Timers()
    timers.patch(model, "collect_rollouts", "collection")
    timers.patch(model, "train", "train")
    timers.patch(model, "update_normalizer", "norm")
    timers.patch(model, "_ext", "norm")
    timers.patch(model, "update", "update_call")
    buf = model.replay_buffer
    timers.patch(buf, "sample", "sample")
    timers.patch(buf, "compute_reward", "reward")

    def split(t: Timers, total: float) -> dict[str, float]:
        return {
            "sampling": t["sample"] - t["reward"],
            "reward": t["reward"],
            "normalise": t["norm"],
            "update": t["train"] - t["sample"] - t["norm"],
            "collection": t["collection"],
        }

    return Row("suite core" if bf16 else "suite fp32", model, 2 * horizon() * n_envs, 40, timers, split)


# -- subprocesses: memory and packing ----------------------------------------------------------------------
def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def buffer_arrays(buf: Any) -> Iterator[np.ndarray]:
    for value in vars(buf).values():
        if isinstance(value, dict):
            yield from (v for v in value.values() if isinstance(v, np.ndarray))
        elif isinstance(value, np.ndarray) and value.dtype != object:
            yield value


def memory_worker(which: str, n_envs: int) -> dict[str, Any]:
    """Build a trial's model with a 1e6 buffer and fill every array of the buffer (touching its pages)."""
    import stable_baselines3  # noqa: F401  (imports before the first reading)

    import envs  # noqa: F401
    import methods  # noqa: F401

    base = rss_mb()
    path = stock_path(n_envs, 0) if which == "stock" else suite_path(n_envs, 0, 1)
    buf = path.model.replay_buffer
    nbytes = 0
    for array in buffer_arrays(buf):
        array[...] = 1
        nbytes += array.nbytes
    return {
        "trial_mb": rss_mb() - base,
        "arrays_mb": nbytes / 2**20,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "obs_dtype": str(buf.observations["observation"].dtype),
    }


def packing_worker(n_envs: int, seconds: float, threads: int, seed: int) -> dict[str, Any]:
    """One suite trial: built, 'ready', wait for a line on stdin, then whole cycles for ``seconds`` (the first
    cycle includes the first call's set-up costs, for either packing alike). A trial slowed down so much
    that it is still running at ``CUT * seconds`` (oversubscribed threads) is cut there, mid-cycle."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Deadline(BaseCallback):
        def __init__(self, at: float) -> None:
            super().__init__()
            self.at = at

        def _on_step(self) -> bool:
            return time.perf_counter() < self.at

    path = suite_path(n_envs, seed, threads)
    print("ready", flush=True)
    sys.stdin.readline()
    model, start = path.model, time.perf_counter()
    first, deadline, cut = model.num_timesteps, start + CUT * seconds, False
    while time.perf_counter() - start < seconds and not cut:
        model.learn(path.cycle_steps, reset_num_timesteps=False, callback=Deadline(deadline))
        cut = time.perf_counter() >= deadline
    return {"steps": model.num_timesteps - first, "seconds": time.perf_counter() - start, "cut": cut}


def _spawn(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "protocols.bench", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )


def _result(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"bench subprocess failed ({proc.returncode}): {out[-1000:]} {err[-2000:]}")
    return dict(json.loads(out.strip().splitlines()[-1]))


@dataclass
class Packing:
    """Two 1-thread suite trials side by side, then one 2-thread trial: their total env steps/s.

    The three processes are started (imports, model) together with the other rows' setup and wait, idle,
    for their turn; each then runs whole cycles for ``seconds``.
    """

    n_envs: int
    seconds: float
    pair: list[subprocess.Popen[str]] = field(default_factory=list)
    single: list[subprocess.Popen[str]] = field(default_factory=list)

    def start(self) -> None:
        args = (str(self.n_envs), str(self.seconds))
        self.pair = [_spawn("--packing", *args, "1", str(seed)) for seed in (0, 1)]
        self.single = [_spawn("--packing", *args, "2", "2")]

    def wait_ready(self) -> None:
        for proc in (*self.pair, *self.single):
            assert proc.stdout is not None
            while (line := proc.stdout.readline()) and line.strip() != "ready":
                pass

    @staticmethod
    def _go(procs: list[subprocess.Popen[str]]) -> tuple[float, bool]:
        for proc in procs:
            assert proc.stdin is not None
            try:
                proc.stdin.write("go\n")
                proc.stdin.flush()
            except BrokenPipeError:  # it died while setting up: _result says why
                pass
        results = [_result(proc) for proc in procs]
        return sum(r["steps"] / r["seconds"] for r in results), any(r["cut"] for r in results)

    def run(self) -> dict[str, float]:
        (two, cut2), (one, cut1) = self._go(self.pair), self._go(self.single)
        return {"2 x 1 thread": two, "1 x 2 threads": one, "cut": float(cut1 or cut2)}


# -- the bench ---------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    W, S = args.n_envs, args.seconds
    t0 = time.perf_counter()
    th.set_num_threads(args.threads)
    mem_procs = [] if args.no_memory else [_spawn("--memory", which, str(W)) for which in ("stock", "suite")]
    pack = Packing(W, max(6.0, 0.06 * S))
    if not args.no_packing:
        pack.start()
    stock, suite = stock_path(W, args.seed), suite_path(W, args.seed, args.threads)
    fp32 = suite_path(W, args.seed, args.threads, bf16=False)  # gradient steps only: how much is bf16's
    paths = [stock, suite]
    memory = {p.name: _result(proc) for p, proc in zip(paths, mem_procs, strict=False)}
    for p in (*paths, fp32):  # a first cycle fills the buffers and warms everything up
        p.cycle(record=False)

    model = suite.model
    batches = {B: model.sample_batch(B) for B in (256, 256 * W)}
    variants = [(B, *column) for B in batches for column in LIMIT_COLUMNS]
    obs_dim, act_dim = batches[256].obs.shape[1], batches[256].actions.shape[1]
    loops = {
        v: LimitLoop(obs_dim, act_dim, gamma=model.gamma, bf16=v[1] != "fp32", fp32_heads=v[1] == HEADS, fused=v[2])
        for v in variants
    }
    calls: dict[Variant, list[float]] = {v: [] for v in variants}

    polyak: list[float] = []

    def limit_round(steps: int) -> None:
        """``steps`` updates per variant (a quarter at the big batch), each timed, then one polyak update."""
        for v, loop in loops.items():
            b = batches[v[0]]
            for _ in range(steps if v[0] == 256 else max(2, steps // 4)):
                start = time.perf_counter()
                loop.step(b.obs, b.next_obs, b.actions, b.rewards, b.dones)
                calls[v].append(time.perf_counter() - start)
            start = time.perf_counter()
            loop.polyak()
            polyak.append(time.perf_counter() - start)

    limit_round(3)  # warm-up
    for v in variants:
        calls[v].clear()
    if not args.no_packing:
        pack.wait_ready()  # no setup of another process runs during the timed rounds
    t_setup = time.perf_counter() - t0
    rounds_until = time.perf_counter() + (0.3 if not args.no_packing else 0.6) * S
    rounds = 0
    while rounds < 2 or (time.perf_counter() < rounds_until and rounds < args.max_rounds):
        limit_round(40)
        for p in paths:
            p.cycle()
        fp32.train_only(10)
        rounds += 1

    t_rounds = time.perf_counter() - t0 - t_setup
    per_update_polyak = float(np.median(polyak)) / 40  # HER: one polyak update per cycle of 40 updates
    limit = {v: float(np.percentile(c, QUANTILE)) + per_update_polyak for v, c in calls.items()}
    packed = {} if args.no_packing else pack.run()
    phases = {"setup": t_setup, "rounds": t_rounds, "packing": time.perf_counter() - t0 - t_setup - t_rounds}
    best = {p.name: p.best() for p in (*paths, fp32)}
    report(args, rounds, limit, best, memory, packed, phases, core_bf16=bool(suite.model.bf16))
    return 0


def _fmt_limit(v: Variant) -> str:
    return f"{v[1]}, {'fused' if v[2] else 'for-loop'} Adam"


def _table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, *rows]:
        print("  " + r[0].ljust(widths[0]) + "".join(c.rjust(w + 2) for c, w in zip(r[1:], widths[1:], strict=True)))


def report(
    args: argparse.Namespace,
    rounds: int,
    limit: dict[Variant, float],
    best: dict[str, dict[str, float]],
    memory: dict[str, dict[str, Any]],
    pack: dict[str, float],
    phases: dict[str, float],
    core_bf16: bool = True,
) -> None:
    W = args.n_envs
    B = 256 * W
    stock, suite = best["SB3 stock"], best["suite core"]
    cycle_steps = 2 * horizon() * W
    print(
        f"tatd bench train: {ENV_ID}, W={W} envs, batch {B}; a cycle = {cycle_steps} env steps (2 episodes per env) "
        f"+ 40 gradient steps; {args.threads} torch thread(s); best of {rounds} interleaved rounds; "
        + ", ".join(f"{k} {v:.0f} s" for k, v in phases.items())
    )
    precision = "bf16 hidden layers, fp32 heads" if core_bf16 else "fp32 (this CPU has no native bf16)"
    print(f"the core's update runs in {precision}")
    print(
        f"\ncompute limit: plain torch, eager, tensors in memory; ms per update, the {QUANTILE}th percentile of "
        "per-call times, plus 1/40 of a polyak update"
    )
    fastest: dict[int, Variant] = {}
    rows = []
    for b in sorted({v[0] for v in limit}):
        fastest[b] = min((v for v in limit if v[0] == b), key=lambda v: limit[v])
        rows.append([str(b), *(f"{limit[(b, *column)] * 1e3:.2f}" for column in LIMIT_COLUMNS)])
    _table(["batch", *(f"{p}{', fused Adam' if f else ''}" for p, f in LIMIT_COLUMNS)], rows)
    for b, v in fastest.items():
        print(f"  fastest at batch {b}: {_fmt_limit(v)} ({limit[v] * 1e3:.2f} ms)")
    lim = limit[fastest[B]]
    core = core_variant(B, core_bf16)
    same = limit[core]

    print(f"\nthroughput at batch {B} (limit: the fastest above; other rows: their fastest train phase)")
    rows = [["limit", f"{1 / lim:.1f}", f"{lim * 1e3:.2f}", f"{lim * 1e3:.2f}", f"{lim * 1e3:.2f}", "-", "-"]]
    for name, r in best.items():
        mem = memory.get(name, {})
        rows.append(
            [
                name,
                f"{1 / r['grad_step']:.1f}",
                f"{r['grad_step'] * 1e3:.2f}",
                f"{r['update_step'] * 1e3:.2f}",
                f"{r['update_call'] * 1e3:.2f}" if "update_call" in r else "-",
                f"{cycle_steps / r['total']:.0f}" if "total" in r else "-",
                f"{mem['peak_mb']:.0f}" if mem else "-",
            ]
        )
    header = ["row", "grad steps/s", "ms/grad step", "update ms", f"p{QUANTILE} update call", "env steps/s"]
    _table([*header, "peak MB (1e6 buf)"], rows)
    print("\ntime split of the fastest cycle, seconds")
    rows = [
        [name, *(f"{r[k]:.3f}" for k in SPLIT), f"{r['total'] - sum(r[k] for k in SPLIT):.3f}", f"{r['total']:.3f}"]
        for name, r in best.items()
        if "total" in r
    ]
    _table(["row", *SPLIT, "other", "cycle"], rows)
    print("  (stock recomputes rewards of relabelled samples only and has no normaliser; suite fp32: the suite")
    print("  with bf16=False, gradient steps only, 10 per round, on the warm-up cycle's episodes)")
    for name, mem in memory.items():
        print(
            f"  {name}: full 1e6-transition buffer, {mem['obs_dtype']} observations: {mem['arrays_mb']:.0f} MB of "
            f"arrays; the trial (model, envs, buffer) adds {mem['trial_mb']:.0f} MB to the bare process, "
            f"peak RSS {mem['peak_mb']:.0f} MB"
        )
    print("\nratios")
    ratios = [
        ("suite/stock gradient steps/s", stock["grad_step"] / suite["grad_step"], "(goal >= 1.60x)"),
        ("suite/stock update alone", stock["update_step"] / suite["update_step"], ""),
        ("suite fp32/stock gradient steps/s (no bf16)", stock["grad_step"] / best["suite fp32"]["grad_step"], ""),
        ("suite/stock env steps/s over whole cycles", stock["total"] / suite["total"], ""),
        (f"suite/limit time per update (p{QUANTILE} per call)", suite["update_call"] / lim, "(goal <= 1.25x)"),
        (f"suite/limit at the core's precision ({core[1]}, p{QUANTILE})", suite["update_call"] / same, ""),
        ("suite/limit time per update (fastest train phase)", suite["update_step"] / lim, ""),
        ("suite/limit time per gradient step, with sampling", suite["grad_step"] / lim, ""),
    ]
    for label, value, goal in ratios:
        print(f"  {label:<60} {value:.2f}x  {goal}".rstrip())
    if pack:
        two, one = pack["2 x 1 thread"], pack["1 x 2 threads"]
        print(
            f"\npacking (suite, W={W}): two 1-thread trials side by side {two:.0f} env steps/s in total; "
            f"one 2-thread trial {one:.0f} env steps/s; packed/single {two / one:.2f}x"
        )
        if pack.get("cut"):
            print(f"  (a trial was cut mid-cycle at {CUT}x its window: fewer gradient steps in its count, so its rate")
            print("  is an upper bound; two threads on cores shared with other work stall on every op)")
    if args.json:
        numbers = {
            "limit": {f"{v[0]} {_fmt_limit(v)}": t for v, t in limit.items()},
            "rows": best,
            "memory": memory,
            "packing": pack,
            "rounds": rounds,
            "n_envs": W,
            "threads": args.threads,
            "phases": phases,
            "core_bf16": core_bf16,
        }
        store.atomic_write_text(Path(args.json), json.dumps(numbers, indent=2))  # makes its folder, as checked


def main(argv: list[str] | None = None) -> int:
    """Entry of the bench's subprocesses: ``--memory WHICH W`` or ``--packing W SECONDS THREADS SEED``."""
    argv = sys.argv[1:] if argv is None else argv
    import warnings

    warnings.filterwarnings("ignore")
    if len(argv) == 3 and argv[0] == "--memory":
        out = memory_worker(argv[1], int(argv[2]))
    elif len(argv) == 5 and argv[0] == "--packing":
        out = packing_worker(int(argv[1]), float(argv[2]), int(argv[3]), int(argv[4]))
    else:
        print("run the bench with `tatd bench train`", file=sys.stderr)
        return 2
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
