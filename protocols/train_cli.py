"""``tatd train``: one method, one seed, as a one-trial protocol run.

It builds the protocol its flags describe (``name = "train"``, one method with its ``--set`` overrides, one
seed) and hands it to the runner that ``tatd run`` uses: the same trial folder (``OUT/METHOD/seed-S`` with
``trial.json``, ``evals.csv``, ``train.log``, the saved state and the lock), the same evaluation seeds, the
same provenance, and the same resume (rerun the same command after a SIGTERM or a kill). ``tatd report OUT``
renders it like any store.
"""

from __future__ import annotations

import argparse
import importlib
import os
import tomllib
from pathlib import Path
from typing import Any

from protocols.runner_cli import LOCAL_RESULTS, METHODS_MODULE_ENV, launch, load_methods_modules
from protocols.spec import NOMINAL_DELTA

TRAIN_PROTOCOL = "train"
"""The name of the protocol ``tatd train`` builds; its default store is ``results/local/train``."""


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``tatd train``."""
    from protocols.runner_cli import add_methods_module_option

    p = sub.add_parser("train", help="train one method with one seed (a one-trial protocol run) and print its success")
    p.add_argument("method")
    p.add_argument("--steps", type=int, required=True, help="environment steps in all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default=None, help="two-cube task (A1, A2, T) the method is trained for (default T)")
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
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"results store (default {LOCAL_RESULTS / TRAIN_PROTOCOL}); the trial goes to OUT/METHOD/seed-S",
    )
    p.add_argument(
        "--tensorboard", action="store_true", help="TensorBoard logs in OUT/METHOD/seed-S/tensorboard (the extra)"
    )
    add_methods_module_option(p)
    p.set_defaults(func=cmd_train)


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


def train_protocol(args: argparse.Namespace) -> dict[str, Any]:
    """The protocol document (as a parsed TOML file would be) that ``tatd train``'s flags describe."""
    task = args.env or (args.task if args.task is not None else "T")
    return {
        "name": TRAIN_PROTOCOL,
        "description": f"tatd train {args.method}",
        "task": task,
        "seeds": [args.seed],
        "budget": {"total_steps": args.steps},
        "eval": {
            "interval": min(args.eval_interval, args.steps),
            "episodes": args.eval_episodes,
            "task": args.env or args.eval_task or task,
            "delta": NOMINAL_DELTA,
        },
        "methods": {args.method: parse_overrides(args.set)},
    }


def cmd_train(args: argparse.Namespace) -> int:
    """``tatd train``: validate (one line, exit 2, nothing written), then run the one trial."""
    from protocols import store
    from protocols.spec import parse_protocol, registry_checker
    from protocols.trials import expand

    module = os.environ.get(METHODS_MODULE_ENV, "methods")
    _check_flags(args)
    where = f"tatd train {args.method}"
    try:
        protocol = parse_protocol(train_protocol(args), where, registry_checker(module))
    except ValueError as exc:  # a ProtocolError names the file and key; here they are the flags
        problem = str(exc).removeprefix(f"{where}: ")
        task_flag = "--env: " if args.env else "--task: "
        flags = [(f"methods.{args.method}: ", ""), ("seeds: ", "--seed: "), ("task: ", task_flag)]
        flags += [("eval.seed: ", "--eval-episodes: "), ("eval.", "--eval-")]
        for key, flag in flags:
            problem = flag + problem.removeprefix(key) if problem.startswith(key) else problem
        raise ValueError(problem) from None
    (trial,) = expand(protocol, methods_module=module)
    registry = importlib.import_module(module)
    cycle = registry.make_method(trial.registry_name, dict(trial.overrides)).cycle_steps(trial.task)
    if args.steps % cycle:  # a method trains whole cycles (its envs' episodes, then its updates)
        steps = -(-args.steps // cycle) * cycle
        print(f"{trial.method}: --steps {args.steps} is rounded up to whole cycles of {cycle} steps: {steps} steps")
    run = argparse.Namespace(
        out=args.out, threads=args.threads, workers=1, backend="local", address=None,
        tensorboard=args.tensorboard, dry_run=False, yes=True,
    )  # fmt: skip
    code = launch(protocol, [trial], run, module, ray="")
    folder = (args.out or LOCAL_RESULTS / TRAIN_PROTOCOL) / trial.relpath
    rows = store.read_evals(folder / store.EVALS_FILE)
    if code == 0 and rows:
        last = rows[-1]
        print(
            f"{trial.method} on {trial.eval_task}: success {float(last['success']):.3f} at the nominal threshold "
            f"after {last['step']} steps ({trial.eval_episodes} episodes); trial folder {folder}"
        )
    return code


def _check_flags(args: argparse.Namespace) -> None:
    """Raise ``ValueError`` (one line) for a bad number; adds the ``--methods-module`` methods. The protocol
    parser checks the rest (seed, settings, task and env ids) after this."""
    if args.env and (args.task is not None or args.eval_task is not None):
        flag = "--task" if args.task is not None else "--eval-task"
        raise ValueError(f"{flag}: a two-cube task, not used with --env (that env is trained and scored)")
    for flag, value, minimum in (
        ("--steps", args.steps, 1),
        ("--eval-interval", args.eval_interval, 1),
        ("--eval-episodes", args.eval_episodes, 1),
        ("--threads", args.threads, 1),
    ):
        if value < minimum:
            raise ValueError(f"{flag} must be >= {minimum}, got {value}")
    load_methods_modules(args.methods_modules)
