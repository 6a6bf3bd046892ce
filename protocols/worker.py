"""One trial, in its own process: seed everything, train, evaluate at every checkpoint, store the results.

``python -m protocols.worker`` reads a job (JSON) on stdin and runs it; the local backend starts one such
process per trial with stdout and stderr going to the trial's ``train.log``. The Ray backend calls
:func:`run_trial` inside a Ray worker process, which runs one trial after another.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import numbers
import os
import platform
import random
import shutil
import socket
import sys
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from protocols import store
from protocols.trials import Trial

PACKAGES = (
    "tatd-suite",
    "torch",
    "stable-baselines3",
    "gymnasium",
    "gymnasium-robotics",
    "mujoco",
    "numpy",
)
"""Packages whose versions every ``trial.json`` records."""


@dataclass(frozen=True)
class Job:
    """A trial plus how to run it (none of this changes the result, so none of it is in the trial id)."""

    trial: Trial
    """What to run."""
    folder: str
    """Where its files go (``results/NAME/METHOD/seed-S`` or a scratch folder on a Ray node)."""
    threads: int = 1
    """torch intra-op threads (and OMP/MKL threads) of the trial: set before the method is built, which
    leaves them alone (the runner's ``--threads``, with ``cores / threads`` trials at once)."""
    methods_module: str = "methods"
    """Module with ``REGISTRY`` and ``make_method`` (tests point it at their fake methods)."""
    tensorboard: bool = False
    """TensorBoard logs in ``FOLDER/tensorboard`` (:data:`TENSORBOARD`): the method's own, from SB3's logger
    (``Method.tensorboard_log``), and the runner's evaluations in its ``runner`` run."""
    save_every: int = 0
    """Save a resumable trial's training state every this many steps as well (``Method.save_every``; the
    runner's ``--save-every``); 0: only when a signal stops it."""
    provenance: Mapping[str, Any] = field(default_factory=dict)
    """What the launching side knows: protocol file, command, git commit."""

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict read back by :meth:`from_json`."""
        return {
            "trial": self.trial.to_json(),
            "folder": self.folder,
            "threads": self.threads,
            "methods_module": self.methods_module,
            "tensorboard": self.tensorboard,
            "save_every": self.save_every,
            "provenance": dict(self.provenance),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Job:
        """Inverse of :meth:`to_json`."""
        return cls(
            trial=Trial.from_json(data["trial"]),
            folder=data["folder"],
            threads=int(data.get("threads", 1)),
            methods_module=data.get("methods_module", "methods"),
            tensorboard=bool(data.get("tensorboard", False)),
            save_every=int(data.get("save_every", 0)),
            provenance=data.get("provenance", {}),
        )


WORK = "work"
"""A trial's work folder: where a resumable method keeps its training state when stopped."""
TENSORBOARD = "tensorboard"
"""A trial's TensorBoard folder (``tatd run --tensorboard``): SB3's runs (``DDPG_1``, ``PPO_1``) and ``runner``."""


def thread_env(threads: int) -> dict[str, str]:
    """Environment variables that cap the BLAS/OpenMP threads of a trial process."""
    n = str(threads)
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n}


def seed_everything(seed: int, threads: int) -> None:
    """Seed Python, NumPy and torch, and set torch's thread counts (env and action space: the method)."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    with contextlib.suppress(RuntimeError):  # only settable before the first parallel work
        torch.set_num_interop_threads(1)


def package_versions() -> dict[str, str]:
    """Installed versions of :data:`PACKAGES`."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def cpu_description() -> str:
    """CPU model and core count of this host."""
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{model} ({os.cpu_count()} logical cores)"


def _previous_attempt(folder: Path, trial_id: str) -> tuple[int, list[dict[str, Any]], dict[str, Any] | None]:
    """What an earlier attempt of this trial left: the number of this attempt, and, when that attempt saved
    a training state (stopped by SIGTERM or SIGINT), its evaluation rows up to the state's step and the
    state's step and training seconds (``saved_progress``), to resume from. Everything else it left is
    removed, and so is a state of other settings."""
    from methods import state

    previous = store.last_attempt(store.read_json(folder / store.TRIAL_FILE) or {})
    attempt = int(previous.get("attempt", 0)) + 1
    saved = state.saved_progress(folder / WORK) if previous.get("id") == trial_id else None
    rows = [store.parse_row(r) for r in store.read_evals(folder / store.EVALS_FILE)] if saved else []
    rows = [r for r in rows if saved and int(r["step"]) <= saved["step"]]
    probed = [folder / name for name in store.PROBE_FILES]  # what probes stored of the previous policy
    for path in [folder / store.EVALS_FILE, *folder.glob(f"{store.POLICY_STEM}.*"), *probed]:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    if saved is None:
        state.remove(folder / WORK)
        shutil.rmtree(folder / TENSORBOARD, ignore_errors=True)  # curves of an attempt that is not continued
        return attempt, [], None
    store.atomic_write_text(folder / store.EVALS_FILE, store.evals_csv(rows))
    return attempt, rows, saved


def run_trial(job: Job) -> str:
    """Run ``job``; returns the final status that its ``trial.json`` records: ``done``, ``interrupted`` (a
    SIGTERM or SIGINT stopped training with its state saved: a rerun resumes it) or ``failed``."""
    from methods.base import TrainingInterrupted
    from methods.core import native_bf16

    trial = job.trial
    folder = Path(job.folder)
    folder.mkdir(parents=True, exist_ok=True)
    seed_everything(trial.seed, job.threads)
    previous_record = store.read_json(folder / store.TRIAL_FILE) or {}
    attempt, rows, saved = _previous_attempt(folder, trial.id)
    started = time.time() - (saved["elapsed_s"] if saved else 0.0)  # a resumed trial's clock goes on
    record: dict[str, Any] = {
        "id": trial.id,
        "method": trial.method,
        "seed": trial.seed,
        "protocol": trial.protocol,
        "status": "running",
        "attempt": attempt,
        "settings": trial.settings,
        "trial": trial.to_json(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cpu": cpu_description(),
        "bf16_native": native_bf16(),  # a DDPG+HER trial's bf16 setting runs in fp32 without it
        "threads": job.threads,
        "versions": package_versions(),
        "started_at": _iso(time.time()),
        "resumed_at_step": saved["step"] if saved else None,
        **dict(job.provenance),
    }
    last = store.last_attempt(previous_record)  # the runner's queued record keeps it under "previous"
    if saved and last.get("reused"):  # begun from another trial's stage snapshot (protocols.reuse)
        record["reused"] = last["reused"]
    if trial.config.get("init_from"):  # a warm start: the states it descends from, with their commands
        from methods import state

        if saved and last.get("warm_start"):  # a resume: its first start's, whatever is left now
            record["warm_start"] = last["warm_start"]
        else:
            with contextlib.suppress(FileNotFoundError, ValueError, OSError):  # training says what is wrong
                record["warm_start"] = state.lineage(str(trial.config["init_from"]))
    store.atomic_write_json(folder / store.TRIAL_FILE, record)
    try:
        if trial.module:
            record["method_source"] = method_source(trial.module)
        policy = _train(job, folder, rows, started)
        record["policy_file"] = _save_policy(policy, folder)
        record["policy_class"] = f"{type(policy).__module__}:{type(policy).__qualname__}"
        record["status"] = "done"
    except TrainingInterrupted as stop:  # not a failure: the state is saved and the next attempt resumes it
        record["status"] = "interrupted"
        record["error"] = str(stop)
        record["saved_state"] = {"step": stop.step, "path": str(stop.state)}
    except Exception as exc:
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc()
        print(record["traceback"], file=sys.stderr, flush=True)
    record["finished_at"] = _iso(time.time())
    record["wall_time_s"] = round(time.time() - started, 3)
    record["env_steps"] = rows[-1]["step"] if rows else 0
    record["final_success"] = rows[-1]["success"] if rows else None
    record["checkpoints"] = len(rows)
    store.atomic_write_json(folder / store.TRIAL_FILE, record)
    return str(record["status"])


def method_source(module_name: str) -> dict[str, str]:
    """Where a method from outside the suite came from: its module (added to the registry here, as it was
    where the trial was launched), that module's file, the file's SHA-256 and the git commit of its folder."""
    import hashlib

    from methods import add_methods
    from protocols.runner_cli import git_commit

    add_methods(module_name)
    path = Path(getattr(sys.modules[module_name], "__file__", None) or "")
    source = {"module": module_name, "file": str(path), "sha256": "", "git_commit": "unknown"}
    if path.is_file():
        source["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
        source["git_commit"] = git_commit(path.parent)
    return source


def tensorboard_scalars(row: Mapping[str, Any]) -> dict[str, float]:
    """The numbers of an ``evals.csv`` row as TensorBoard tags: ``train/COLUMN`` (less a ``train_`` prefix) for
    :data:`store.TRAINING_COLUMNS`, the charts of SB3's own ``train/`` statistics; ``eval/COLUMN`` for the rest (not
    the step, the run's clock or the stage's name)."""
    out = {}
    for key, value in row.items():
        if key in ("step", "wall_time_s") or isinstance(value, bool) or not isinstance(value, numbers.Real):
            continue
        tag = f"train/{key.removeprefix('train_')}" if key in store.TRAINING_COLUMNS else f"eval/{key}"
        out[tag] = float(value)
    return out


def checkpoint_line(row: Mapping[str, Any], eval_delta: float) -> str:
    """train.log's line for one checkpoint: success at the nominal delta on the evaluation task and on the
    stage, then, where a curriculum trains at another delta, the stage's success at that delta (the
    number the curriculum steps on)."""
    line = (
        f"step {row['step']}: success {row['success']:.3f} at {eval_delta * 100:g} cm "
        f"(stage {row['stage']}: {row['success_stage']:.3f}"
    )
    if "success_delta_stage" in row and not math.isclose(float(row["delta"]), eval_delta, abs_tol=1e-6):
        line += f"; at its training delta {float(row['delta']) * 100:g} cm: {row['success_delta_stage']:.3f}"
    return line + ")"


def _train(job: Job, folder: Path, rows: list[dict[str, Any]], started: float) -> Any:
    from methods.base import Budget
    from protocols.evaluation import CheckpointEvaluator

    trial = job.trial
    module = importlib.import_module(job.methods_module)
    method = module.make_method(trial.registry_name, dict(trial.overrides))
    method.save_every = job.save_every
    board = None
    if job.tensorboard:
        from stable_baselines3.common.logger import configure

        method.tensorboard_log = str(folder / TENSORBOARD)
        board = configure(str(folder / TENSORBOARD / "runner"), ["tensorboard"])  # flushed at every dump
    budget = Budget(trial.total_steps, trial.eval_interval, dict(trial.stage_steps))
    scorer = CheckpointEvaluator(trial.eval_task, trial.eval_episodes, trial.eval_seed, trial.eval_delta)

    def score(
        step: int, policy: Any, stage: str | None, delta: float | None, extras: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        t0 = time.time()
        metrics = scorer(policy, stage, delta)
        row: dict[str, Any] = {
            **metrics,  # scores and the task family's diagnostics, then the method's training statistics
            **{k: v for k, v in (extras or {}).items() if k in store.DIAGNOSTIC_COLUMNS},
            "step": int(step),
            "wall_time_s": round(t0 - started, 3),
            "success": metrics["success"],
            "mean_return": metrics["mean_return"],
            "stage": stage or trial.eval_task,
            "delta": round(trial.eval_delta if delta is None else float(delta), 6),
            "success_stage": metrics["success_stage"],
            "mean_return_stage": metrics["mean_return_stage"],
        }
        row["eval_time_s"] = round(time.time() - t0, 3)
        rows.append(row)
        store.atomic_write_text(folder / store.EVALS_FILE, store.evals_csv(rows))
        if board is not None:
            for tag, value in tensorboard_scalars(row).items():
                board.record(tag, value)
            board.dump(row["step"])
        print(checkpoint_line(row, trial.eval_delta), flush=True)
        return row

    def on_checkpoint(step: int, policy: Any, extras: Mapping[str, Any]) -> dict[str, float]:
        stage = extras.get("stage")
        delta = extras.get("delta")
        row = score(step, policy, None if stage is None else str(stage), None if delta is None else delta, extras)
        keys = ("success", "success_stage", "success_delta_stage")
        return {k: row[k] for k in keys if k in row}

    try:
        policy = method.train(trial.task, budget, trial.seed, on_checkpoint=on_checkpoint, workdir=folder / WORK)
        if not rows or rows[-1]["step"] < trial.total_steps:
            last = rows[-1] if rows else {}
            score(trial.total_steps, policy, last.get("stage"), last.get("delta"))
    finally:
        scorer.close()
        if board is not None:
            board.close()
    return policy


def _save_policy(policy: Any, folder: Path) -> str:
    """Save atomically: to a hidden name, then rename to ``policy<suffix>``; returns the file name."""
    stem = f".{store.POLICY_STEM}-{os.getpid()}"
    written = Path(policy.save(folder / f"{stem}.pt"))
    final = folder / f"{store.POLICY_STEM}{written.name.removeprefix(stem)}"
    os.replace(written, final)
    return final.name


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(t))


def main() -> int:
    """Entry of a trial process: a :class:`Job` as JSON on stdin."""
    job = Job.from_json(json.loads(sys.stdin.read()))
    status = run_trial(job)
    return 0 if status == "done" else 1


if __name__ == "__main__":
    sys.exit(main())
