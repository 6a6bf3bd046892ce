"""Subcommands of ``tatd`` owned by this package: ``tatd run``, ``tatd train`` (``protocols.train_cli``),
``tatd probe`` (``protocols.probes``), ``tatd status``, ``tatd methods`` and ``tatd bench train``."""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocols.argtypes import count, natural, positive
from protocols.cost import LOCAL_LIMIT_HOURS

if TYPE_CHECKING:
    from protocols.spec import Protocol
    from protocols.trials import Trial

METHODS_MODULE_ENV = "TATD_METHODS_MODULE"
"""Environment variable naming the module with ``REGISTRY``/``make_method`` (default ``methods``; tests
point it at their fake methods). It replaces the suite's methods; ``--methods-module`` adds to them."""


def add_methods_module_option(parser: argparse.ArgumentParser) -> None:
    """``--methods-module MODULE`` (repeatable): a module whose ``METHODS`` join the registry."""
    parser.add_argument(
        "--methods-module",
        action="append",
        default=[],
        dest="methods_modules",
        metavar="MODULE",
        help="a module of your own (e.g. mypkg.mymethods) whose METHODS join the suite's (repeatable)",
    )


def load_methods_modules(modules: list[str]) -> None:
    """Add each ``--methods-module``'s methods to the registry; a problem is one line (exit 2)."""
    from methods import MethodsModuleError, add_methods

    for module in modules:
        try:
            add_methods(module)
        except MethodsModuleError as exc:
            raise ValueError(f"--methods-module: {exc}") from None


def list_methods(args: argparse.Namespace) -> int:
    """``tatd methods``: every registered method, with the module it came from if not the suite's."""
    from methods import REGISTRY, SOURCES

    load_methods_modules(args.methods_modules)
    for name, cls in REGISTRY.items():
        print(f"{name:18s} {cls.description}" + (f" [{SOURCES[name]}]" if name in SOURCES else ""))
    return 0


def bench_train(args: argparse.Namespace) -> int:
    from protocols import store
    from protocols.bench import run

    if args.json is not None:  # checked before the bench's minutes, not after
        store.check_out_file(args.json, "--json")
    return run(args)


LOCAL_RESULTS = Path("results") / "local"
"""Where a run goes without ``--out``: never into a committed store such as ``results/quick``, whose
trials would all be "already done"."""


def add_parsers(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add this package's subcommands (and ``tatd bench`` targets) to the parser."""
    from protocols import probes, train_cli

    p = sub.add_parser("methods", help="list the registered methods")
    add_methods_module_option(p)
    p.set_defaults(func=list_methods)
    train_cli.add_parsers(sub)
    probes.add_parsers(sub)

    p = bench.add_parser("train", help="training speed of the DDPG+HER core vs SB3's stock path and the compute limit")
    p.add_argument("--seconds", type=positive, default=150.0, help="target wall time of the whole bench")
    p.add_argument("--n-envs", type=count, default=8, help="W: envs (emulated HER workers); the batch is 256*W")
    p.add_argument("--threads", type=count, default=1, help="torch threads of every in-process row")
    p.add_argument("--seed", type=natural, default=0)
    p.add_argument("--max-rounds", type=count, default=50, help="at most this many interleaved rounds")
    p.add_argument("--no-packing", action="store_true", help="skip the packing row (three subprocesses)")
    p.add_argument("--no-memory", action="store_true", help="skip the memory rows (two subprocesses)")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers to this file")
    p.set_defaults(func=bench_train)

    run = sub.add_parser("run", help="run a protocol's trials (methods x seeds) into a results store")
    run.add_argument("protocol", help="protocol file, or the name of a shipped one (any protocols/NAME.toml)")
    run.add_argument("--methods", type=_names, help="comma-separated subset of the protocol's methods")
    run.add_argument("--seeds", type=_ints, help="comma-separated seeds instead of the protocol's")
    run.add_argument("--threads", type=int, default=1, help="torch threads per trial (default 1)")
    run.add_argument("--workers", type=int, help="trials at once (default: cores / threads)")
    run.add_argument("--backend", choices=("local", "ray"), default="local")
    run.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    run.add_argument("--out", type=Path, help="results folder (default results/local/PROTOCOL_NAME, which git ignores)")
    add_methods_module_option(run)
    run.add_argument(
        "--tensorboard",
        action="store_true",
        help="TensorBoard logs of every trial in OUT/METHOD/seed-S/tensorboard (the tensorboard extra; local backend)",
    )
    run.add_argument(
        "--save-every",
        type=int,
        default=0,
        metavar="STEPS",
        help="DDPG+HER trials also save their training state every STEPS steps (a kill without a signal loses "
        "at most that; probes can read it); default 0: only when stopped",
    )
    run.add_argument(
        "--reuse",
        type=Path,
        metavar="STORE",
        help="start each curriculum trial from STORE's trial of the same method and seed, at its last stage "
        "snapshot before the stages where their settings differ (protocols.reuse; local backend)",
    )
    run.add_argument(
        "--reuse-method",
        metavar="METHOD",
        help="with --reuse: every trial goes on from STORE's METHOD trial of its seed, not its own method's "
        "(arms of one protocol from one trial's snapshots)",
    )
    run.add_argument(
        "--reuse-at",
        metavar="STAGE",
        help="with --reuse: go on from STORE's snapshot of STAGE (e.g. A2, T-final_delta) and refuse where it has "
        "none yet, instead of from its last snapshot of the stages the trials share (which, while the source "
        "still trains, may be an earlier one)",
    )
    run.add_argument("--dry-run", action="store_true", help="validate, list trials and cost, run nothing")
    run.add_argument(
        "--yes",
        action="store_true",
        help=f"start a local run even when its estimate exceeds {LOCAL_LIMIT_HOURS:g} h (default: refuse)",
    )
    run.set_defaults(func=cmd_run)

    status = sub.add_parser("status", help="what a results store holds: done, running, failed")
    status.add_argument("results", type=Path, help="results folder, e.g. results/quick")
    status.set_defaults(func=cmd_status)


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated method names")
    return names


def _ints(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


DIRTY_SUFFIX = "+dirty"
"""Ends a recorded ``git_commit`` when the tree had uncommitted changes to tracked files."""


def git_commit(root: Path) -> str:
    """``HEAD`` of the repository at ``root`` (:data:`DIRTY_SUFFIX` when the tree has changes), or ``unknown``."""
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (DIRTY_SUFFIX if dirty else "")


def check_tensorboard(backend: str) -> None:
    """What ``--tensorboard`` needs: the tensorboard package, and the local backend (a Ray trial's scratch
    folder does not come back whole)."""
    if importlib.util.find_spec("tensorboard") is None:
        raise ValueError("--tensorboard: the tensorboard package is not installed (pip install -e '.[tensorboard]')")
    if backend != "local":
        raise ValueError(
            "--tensorboard: local backend only (a Ray trial runs in a scratch folder on its node and sends back "
            "only its record, evaluations, policy and log)"
        )


def cmd_run(args: argparse.Namespace) -> int:
    """``tatd run``: validate everything first (nothing is written on bad input), then run."""
    from protocols.spec import load_protocol, registry_checker
    from protocols.trials import expand

    module = os.environ.get(METHODS_MODULE_ENV, "methods")
    load_methods_modules(args.methods_modules)
    protocol = load_protocol(args.protocol, registry_checker(module))
    trials = expand(protocol, args.methods, args.seeds, module)
    return launch(protocol, trials, args, module, ray_command(args, args.out or LOCAL_RESULTS / protocol.name))


def launch(protocol: Protocol, trials: list[Trial], args: argparse.Namespace, module: str, ray: str) -> int:
    """Run validated ``trials`` of ``protocol`` as ``args`` say (``out``, ``threads``, ``workers``, ``backend``,
    ``address``, ``tensorboard``, ``reuse``, ``dry_run``, ``yes``): print the estimate (and ``ray``, the command that
    runs them on a cluster; empty: none), refuse a long local run without ``yes``, then run and print the summary.
    ``tatd run`` and ``tatd train`` (a one-trial protocol) both come here."""
    from protocols import cost, runner, store

    workers = _checked_workers(trials, args)
    cores = os.cpu_count() or 1
    out: Path = args.out or LOCAL_RESULTS / protocol.name
    store.check_out_folder(out, writable=not args.dry_run)  # a dry run only reads the store
    todo, done = runner.pending(trials, out)
    reused(todo, out, args, write=False)  # every plan checked before anything is written
    from methods.core import native_bf16

    here = native_bf16() if args.backend == "local" else None  # Ray: the cluster's CPUs, not this one's
    sps, basis = cost.throughput(protocol.steps_per_second, protocol.steps_per_second_fp32, here)
    estimate = cost.estimate(todo, sps, basis, begun_at(todo, out, args))
    print(
        f"protocol {protocol.name} ({protocol.path}): {len(trials)} trials, {len(done)} already done, "
        f"{len(todo)} to run "
        + (
            f"with {workers} workers x {args.threads} threads (local)"
            if args.backend == "local"
            else f"as Ray tasks of {args.threads} CPU each (the cluster decides how many at once)"
        )
        + f" -> {out}"
    )
    slots = min(workers, cores) if args.backend == "local" else len(todo)
    print(estimate.line(slots))
    if args.backend == "local" and todo and ray:
        print(
            f"on a Ray cluster, one CPU per trial (about {estimate.wall_hours(len(todo)):.2f} h on {len(todo)} "
            f"CPUs): `ray start --head --num-cpus {len(todo)}`, then `{ray}`"
        )
    if args.backend == "local" and not args.dry_run and not args.yes and estimate.wall_hours(slots) > LOCAL_LIMIT_HOURS:
        raise ValueError(
            f"estimated {estimate.wall_hours(slots):.1f} h on {slots} local cores, beyond the "
            f"{LOCAL_LIMIT_HOURS:g} h a local run starts without asking: add --yes (make: YES=1) to start it "
            "here anyway, or run it on Ray as printed above"
        )
    for line in reused(todo, out, args, write=not args.dry_run):
        print(line)
    if args.dry_run:
        for trial in trials:
            print(f"  {trial.id}  {trial.method:<18} seed {trial.seed}  {trial.total_steps} steps")
        return 0
    provenance: dict[str, Any] = {
        "protocol_file": str(Path(protocol.path).resolve()) if Path(protocol.path).is_file() else protocol.path,
        "command": shlex.join(["tatd", *sys.argv[1:]]) if sys.argv[0].endswith("tatd") else shlex.join(sys.argv),
        "git_commit": git_commit(Path(__file__).resolve().parent.parent),
        "backend": args.backend,
        "protocol_methods": [m.name for m in protocol.methods],  # the report's order
    }
    options = runner.RunOptions(
        out=out,
        workers=workers,
        threads=args.threads,
        backend=args.backend,
        address=args.address,
        methods_module=module,
        tensorboard=args.tensorboard,
        save_every=getattr(args, "save_every", 0),
        provenance=provenance,
    )
    try:
        summary = runner.run(trials, options)
    except KeyboardInterrupt:
        print("interrupted: finished trials are kept; rerun the same command to go on", file=sys.stderr)
        return 130
    for line in summary.lines():
        print(line)
    print(f"status: tatd status {out}    report: tatd report {out}")
    return 0 if summary.ok else 1


def reused(todo: Sequence[Trial], out: Path, args: argparse.Namespace, write: bool) -> list[str]:
    """``--reuse STORE`` (``protocols.reuse``): the trials' plans, applied with ``write``; one line each."""
    source: Path | None = getattr(args, "reuse", None)  # `tatd train` has no --reuse
    if source is None:
        for flag in ("reuse_method", "reuse_at"):
            if getattr(args, flag, None):
                raise ValueError(f"--{flag.replace('_', '-')}: says how to go on from --reuse STORE: give --reuse")
        return []
    if args.backend != "local":
        raise ValueError("--reuse: local backend only (a Ray trial starts in a scratch folder on its node)")
    from protocols import reuse, runner

    return reuse.reuse_all(todo, out, source, runner.identity, write=write, method=args.reuse_method, at=args.reuse_at)


def begun_at(todo: Sequence[Trial], out: Path, args: argparse.Namespace) -> dict[str, int]:
    """The step each of ``todo`` goes on from, by trial id: a state its folder in ``out`` saved (a resume), or
    with ``--reuse`` the snapshot it would take (``reuse.plans``, already checked); trials that start afresh are left
    out."""
    from methods import state
    from protocols import reuse, store
    from protocols.worker import WORK

    steps: dict[str, int] = {}
    for trial in todo:
        folder = out / trial.relpath
        record = store.read_json(folder / store.TRIAL_FILE) or {}
        own = store.last_attempt(record).get("id") == trial.id  # as the worker decides to resume
        saved = state.saved_progress(folder / WORK) if own else None
        if saved is not None:
            steps[trial.id] = saved["step"]
    source: Path | None = getattr(args, "reuse", None)  # `tatd train` has no --reuse
    if source is not None and args.backend == "local":
        planned = reuse.plans(todo, out, source, args.reuse_method, args.reuse_at)[1]
        steps.update((trial.id, int(plan["step"])) for trial, plan in planned)
    return steps


def _checked_workers(trials: Sequence[Trial], args: argparse.Namespace) -> int:
    """The number of workers ``args`` ask for, once the threads, warm starts and TensorBoard check out."""
    if args.threads <= 0:
        raise ValueError(f"--threads: must be positive, got {args.threads}")
    if getattr(args, "save_every", 0) < 0:
        raise ValueError(f"--save-every: must be a number of steps, 0 or more, got {args.save_every}")
    if args.backend == "local" and not args.dry_run:  # a dry run only estimates
        check_warm_starts(trials)
    if args.tensorboard:
        check_tensorboard(args.backend)
    workers = args.workers if args.workers is not None else max(1, (os.cpu_count() or 1) // args.threads)
    if workers <= 0:
        raise ValueError(f"--workers: must be positive, got {workers}")
    return int(workers)


def check_warm_starts(trials: Sequence[Trial]) -> None:
    """Every ``init_from`` of ``trials`` holds a saved state (here: on Ray it is a path on the nodes)."""
    for trial in trials:
        source = trial.config.get("init_from")
        if source:
            from methods import state

            try:
                state.lineage(str(source))
            except FileNotFoundError as exc:
                raise ValueError(f"{trial.method}: init_from: {exc}") from None


def ray_command(args: argparse.Namespace, out: Path) -> str:
    """The ``tatd run`` command that runs the same trials into the same folder on a Ray cluster."""
    command = ["tatd", "run", args.protocol]
    if args.methods:
        command += ["--methods", ",".join(args.methods)]
    if args.seeds:
        command += ["--seeds", ",".join(map(str, args.seeds))]
    for module in args.methods_modules:
        command += ["--methods-module", module]
    return shlex.join([*command, "--backend", "ray", "--address", "auto", "--out", str(out)])


def cmd_status(args: argparse.Namespace) -> int:
    """``tatd status``: one line per trial folder, then counts."""
    from protocols import store

    root: Path = args.results
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such results folder")
    states = store.scan(root)
    if not states:
        print(f"{root}: no trials yet")
        return 0
    print(f"{'method':<20} {'seed':>4}  {'status':<11} {'step':>9} {'success':>7}  {'wall':>8}  id")
    for s in states:
        total = s.record.get("settings", {}).get("budget", {}).get("total_steps", "?")
        success = "" if s.last_success is None else f"{s.last_success:.3f}"
        wall = s.record.get("wall_time_s")
        wall_text = "" if wall is None else f"{float(wall):.0f}s"
        print(
            f"{s.method:<20} {s.seed:>4}  {s.status:<11} {f'{s.last_step}/{total}':>9} {success:>7}  "
            f"{wall_text:>8}  {s.record.get('id', '')}"
        )
        if s.status == "failed":
            print(f"{'':<27}{s.record.get('error', '')}")
    counts = {k: sum(s.status == k for s in states) for k in store.STATUSES}
    print(", ".join(f"{n} {k}" for k, n in counts.items() if n))
    return 0
