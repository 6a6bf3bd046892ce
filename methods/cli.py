"""``tatd methods`` and ``tatd train``: list the methods; train one on its own (a quick per-method run)."""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

from envs import seeds


def add_parsers(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``methods`` and ``train`` to ``tatd``."""
    from protocols.runner_cli import add_methods_module_option

    p = sub.add_parser("methods", help="list the registered methods")
    add_methods_module_option(p)
    p.set_defaults(func=list_methods)

    p = sub.add_parser("train", help="train one method on its own and print its evaluated success")
    p.add_argument("method")
    p.add_argument("--steps", type=int, required=True, help="environment steps in all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default="T", help="two-cube task (A1, A2, T) the method is trained for")
    p.add_argument("--env", default=None, help="train and evaluate on this gymnasium id instead (e.g. FetchPush-v4)")
    p.add_argument("--eval-task", default=None, help="task evaluated at each checkpoint (default: --task)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the run (default 1)")
    p.add_argument("--eval-interval", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting; VALUE is a TOML literal (e.g. n_envs=8, stages=['A1'])",
    )
    p.add_argument("--out", type=Path, default=None, help="folder for evals.csv, run.json and policy.pt")
    add_methods_module_option(p)
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run saved in --out (SIGTERM or Ctrl-C stops a run with --out and saves it there)",
    )
    p.set_defaults(func=train)

    p = bench.add_parser("train", help="training speed of the DDPG+HER core vs SB3's stock path and the compute limit")
    p.add_argument("--seconds", type=float, default=150.0, help="target wall time of the whole bench")
    p.add_argument("--n-envs", type=int, default=8, help="W: envs (emulated HER workers); the batch is 256*W")
    p.add_argument("--threads", type=int, default=1, help="torch threads of every in-process row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-rounds", type=int, default=50, help="at most this many interleaved rounds")
    p.add_argument("--no-packing", action="store_true", help="skip the packing row (three subprocesses)")
    p.add_argument("--no-memory", action="store_true", help="skip the memory rows (two subprocesses)")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    p.set_defaults(func=bench_train)


def bench_train(args: argparse.Namespace) -> int:
    from methods.bench import run

    return run(args)


def list_methods(args: argparse.Namespace) -> int:
    from methods import REGISTRY, SOURCES
    from protocols.runner_cli import load_methods_modules

    load_methods_modules(args.methods_modules)
    for name, cls in REGISTRY.items():
        print(f"{name:18s} {cls.description}" + (f" [{SOURCES[name]}]" if name in SOURCES else ""))
    return 0


def _method_module(args: argparse.Namespace) -> dict[str, str]:
    """Adds the ``--methods-module`` methods to the registry; ``{"method_module": MODULE}`` for a method from
    one of them (what ``run.json`` records), nothing for the suite's own."""
    from methods import SOURCES
    from protocols.runner_cli import load_methods_modules

    load_methods_modules(args.methods_modules)
    return {"method_module": SOURCES[args.method]} if args.method in SOURCES else {}


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["n_envs=8", "stages=['A1']"]`` -> ``{"n_envs": 8, "stages": ["A1"]}`` via TOML (no eval)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value  # a bare string
    return out


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


EVAL_SEED = seeds.TRAIN_CLI_EVAL
"""First evaluation seed of ``tatd train`` (episode ``i`` is reset with ``EVAL_SEED + i``)."""

SAME_ON_RESUME = ("method", "task", "seed", "config", "eval_task", "eval_interval", "eval_episodes")
"""What a resumed run must share with the run it continues; ``--steps`` may grow on ``--env`` tasks only."""


def train(args: argparse.Namespace) -> int:
    """``tatd train``. A run with ``--out`` holds that folder's lock from its first read of it to its end, so
    a second run on the same folder is refused."""
    import contextlib

    from protocols import store

    with store.run_lock(args.out) if args.out is not None else contextlib.nullcontext():
        return _train(args)


def _train(args: argparse.Namespace) -> int:
    import dataclasses

    from tqdm import tqdm

    from methods import make_method, state
    from methods.base import Budget, Policy, TrainingInterrupted
    from protocols import store
    from protocols.evaluation import CheckpointEvaluator

    source = _method_module(args)
    overrides = parse_overrides(args.set)
    method = make_method(args.method, overrides)
    task = args.env or args.task
    eval_env = args.env or args.eval_task or args.task
    _check_args(args, task, eval_env)
    out: Path | None = args.out
    meta = {
        "method": args.method,
        "task": task,
        "seed": args.seed,
        "steps": args.steps,
        "config": json.loads(json.dumps(dataclasses.asdict(method.config), default=str)),
        "eval_task": eval_env,
        "eval_interval": args.eval_interval,
        "eval_episodes": args.eval_episodes,
        "threads": args.threads,
        "command": " ".join(sys.argv),
        "commit": git_commit(),
        "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores",
        "python": platform.python_version(),
    }
    meta.update(source)
    saved = state.saved_progress(out) if out is not None else None
    rows: list[dict[str, Any]] = []
    if args.resume:
        meta, rows = _resumed(args, method, meta, saved)
    elif saved is not None:
        raise ValueError(
            f"{out} holds the saved state of a stopped run (step {saved['step']}); "
            "pass --resume to continue it, or choose another --out"
        )
    init_from = getattr(method.config, "init_from", "")
    if init_from and not args.resume:  # a resume keeps the run.json entry of its first start
        meta["warm_start"] = state.lineage(init_from)
    cycle = method.cycle_steps(task)
    steps = -(-args.steps // cycle) * cycle  # training stops between cycles only
    if steps != args.steps:
        print(f"{args.method}: --steps {args.steps} is rounded up to whole cycles of {cycle} steps: {steps} steps")
    clock = state.clock(saved["elapsed_s"] if args.resume and saved else 0.0)
    if out is not None:
        store.atomic_write_json(out / "run.json", meta)
    scorer = CheckpointEvaluator(eval_env, args.eval_episodes, seed=EVAL_SEED)
    done = rows[-1]["step"] if rows else 0
    bar = tqdm(total=steps, initial=done, desc=args.method, unit="step", dynamic_ncols=True)

    def on_checkpoint(step: int, policy: Policy, extras: Any) -> dict[str, float]:
        stage = extras.get("stage")
        metrics = scorer(policy, stage)
        row = {
            "step": step,
            "minutes": round(clock() / 60, 3),
            **metrics,
            "seed": args.seed,
            **{k: v for k, v in extras.items()},
        }
        rows.append(row)
        bar.update(step - bar.n)
        bar.set_postfix(success=f"{metrics['success']:.2f}", stage=stage, delta=extras.get("delta"))
        if out is not None:
            write_csv(out / "evals.csv", rows)
            policy.save(out / "policy.pt")  # the latest checkpoint's: a run cut by a time box keeps it
        return metrics

    import torch

    torch.set_num_threads(args.threads)  # the run's, as a trial's are the runner's (--threads): methods keep them
    try:
        policy = method.train(
            task, Budget(args.steps, args.eval_interval), args.seed, on_checkpoint=on_checkpoint, workdir=out
        )
    except TrainingInterrupted as stop:
        print(f"\n{args.method}: {stop}; rerun the same command with --resume to continue", flush=True)
        return 3
    finally:
        bar.close()
        scorer.close()
    if out is not None:
        policy.save(out / "policy.pt")
    final = rows[-1]["success"] if rows else float("nan")
    print(
        f"{args.method} on {eval_env}: success {final:.3f} at the nominal threshold after {steps} steps "
        f"({clock() / 60:.1f} min, {args.eval_episodes} episodes)"
    )
    return 0


def _check_args(args: argparse.Namespace, task: str, eval_env: str) -> None:
    """Raise ``ValueError`` (one line) for a bad number or an unknown task or env, before anything runs."""
    import envs

    for flag, value, minimum in (
        ("--steps", args.steps, 1),
        ("--eval-interval", args.eval_interval, 1),
        ("--eval-episodes", args.eval_episodes, 1),
        ("--seed", args.seed, 0),
        ("--threads", args.threads, 1),
    ):
        if value < minimum:
            raise ValueError(f"{flag} must be >= {minimum}, got {value}")
    for flag, name in (("--env" if args.env else "--task", task), ("--eval-task", eval_env)):
        try:
            envs.gym_id(name)
        except ValueError as exc:
            raise ValueError(f"{flag}: {exc}") from None


def _comparable(key: str, value: Any, config: Any) -> Any:
    """A saved or new ``run.json`` entry as a resume compares it: a config without the ``SET_ONLY`` fields
    left at their defaults, so runs saved before such a field existed still resume."""
    from protocols.trials import without_unset

    return without_unset(value, config) if key == "config" and isinstance(value, dict) else value


def _resumed(
    args: argparse.Namespace, method: Any, meta: dict[str, Any], saved: dict[str, Any] | None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """For ``--resume``: the run's ``run.json`` with this resume appended, and its rows up to the saved
    state. Raises ``ValueError`` (one line) when there is nothing to resume or the settings differ."""
    from protocols import store

    out: Path | None = args.out
    if out is None:
        raise ValueError("--resume needs --out, the folder of the run to continue")
    if not method.resumable:
        raise ValueError(f"{args.method} cannot resume (only the DDPG+HER family saves its state)")
    if saved is None:
        raise ValueError(f"no saved state in {out}: nothing to resume (run without --resume)")
    before = store.read_json(out / "run.json") or {}
    if before.get("method_module", "") != meta.get("method_module", ""):
        saved_from, now_from = (d.get("method_module") or "the suite" for d in (before, meta))
        raise ValueError(f"--resume with another method_module than the saved run: {saved_from} != {now_from}")
    for key in SAME_ON_RESUME:
        if key in before and _comparable(key, before[key], method.config) != _comparable(key, meta[key], method.config):
            raise ValueError(f"--resume with another {key} than the saved run: {before[key]!r} != {meta[key]!r}")
    if args.steps <= saved["step"]:
        raise ValueError(f"--steps {args.steps} is not beyond the saved run's step {saved['step']}: nothing to resume")
    if args.env is None and before.get("steps", args.steps) != args.steps:  # a two-cube task: a curriculum
        raise ValueError(
            f"--steps must stay {before['steps']} on resume of a two-cube run (its stage budgets and δ schedule "
            "follow from it); only runs on --env tasks can be extended"
        )
    rows = [store.parse_row(r) for r in store.read_evals(out / "evals.csv")]
    resume = {k: meta[k] for k in ("command", "commit", "machine", "threads", "steps")} | {"at_step": saved["step"]}
    return {**before, "steps": args.steps, "resumes": [*before.get("resumes", []), resume]}, [
        r for r in rows if r["step"] <= saved["step"]
    ]


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows atomically (all keys seen, in first-seen order)."""
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)
