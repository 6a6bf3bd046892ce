"""Subcommands of ``tatd`` owned by this package: ``tatd demo`` and ``tatd bench env``."""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs import NOMINAL_DELTA, TASKS, make_env
from protocols import store
from protocols.argtypes import count, natural

BENCH_IDS = ("TwoCube-T-v0", "FetchPickAndPlace-v4")


def add_parsers(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add this package's subcommands (and ``tatd bench`` targets) to the parser."""
    demo = sub.add_parser("demo", help="run the scripted demonstrator and print its success rate at 0.5 cm")
    demo.add_argument("--task", choices=TASKS, default="T")
    demo.add_argument("--episodes", type=count, default=100)
    demo.add_argument("--seed", type=natural, default=0, help="reset seed of the first episode")
    demo.add_argument("--save", metavar="PATH.npz", help="save the episodes as .npz")
    demo.set_defaults(func=run_demo)
    env = bench.add_parser("env", help=f"steps per second of {' and '.join(BENCH_IDS)}")
    env.add_argument("--steps", type=count, default=3000, help="steps per env and round")
    env.add_argument("--rounds", type=count, default=3, help="alternating rounds; the best of each is kept")
    env.set_defaults(func=run_bench_env)


def run_demo(args: argparse.Namespace) -> int:
    """``tatd demo``: collect demonstrations, print the success rate, optionally save them."""
    from envs.demo import collect_demos, demos_path, save_demos

    if args.save:  # checked before the episodes run: bad input writes nothing
        store.check_out_file(demos_path(args.save), "--save")
    demos = collect_demos(args.task, args.episodes, args.seed)
    wins = int(demos["success"].sum())
    print(
        f"demo {args.task}: success {wins}/{args.episodes} = {wins / args.episodes:.3f} "
        f"at delta {NOMINAL_DELTA * 100:g} cm (seeds {args.seed}..{args.seed + args.episodes - 1})"
    )
    if args.save:
        print(f"saved {save_demos(args.save, demos)}")
    return 0


def steps_per_second(env_id: str, steps: int, seed: int = 0) -> float:
    """Steps per second of ``env_id`` under uniformly random actions, resetting at the time limit."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = make_env(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def run_bench_env(args: argparse.Namespace) -> int:
    """``tatd bench env``: both envs in alternating rounds, the best round of each, and their ratio."""
    rounds = [[steps_per_second(env_id, args.steps) for env_id in BENCH_IDS] for _ in range(args.rounds)]
    rates = np.array(rounds)
    best = rates.max(axis=0)
    for env_id, rate in zip(BENCH_IDS, best, strict=True):
        print(f"{env_id:24s} {rate:8.0f} steps/s")
    print(f"ratio {BENCH_IDS[0]} / {BENCH_IDS[1]}: {best[0] / best[1]:.2f}")
    return 0
