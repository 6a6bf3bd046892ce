"""The runner: a protocol's trials on a local process pool (``protocols.local``) or as Ray tasks
(``protocols.ray_backend``), into one results store, with a progress display (``protocols.progress``).

Finished trials (``trial.json`` with ``status = "done"`` and the same id) are skipped; every other trial
(never run, failed, or interrupted by a kill) runs again: from the start, or from the training state that
a resumable method saved when SIGTERM or SIGINT stopped it (the DDPG+HER family; its rows up to that
state are kept). A trial that fails is recorded with its
traceback and the others go on; :func:`run` returns the summary and the CLI exits non-zero if any failed.

Each trial folder is locked while a run may write there (``store.trial_locks``), so runs of other methods
or seeds write into one store side by side; a trial that another live run holds is left to it (listed as
``elsewhere`` in the summary), and a run left with nothing else to do is refused with one line.

Every trial to run is ``queued`` in the store from the start of the run; it is printed as started, and
``running`` in the store, only once a worker has begun it (the local backend: when the trial process has
written its record; Ray: when the task's first message comes back from its worker).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from protocols import store
from protocols.progress import Progress
from protocols.trials import Trial
from protocols.worker import Job


@dataclass(frozen=True)
class RunOptions:
    """How to run (none of it changes any result)."""

    out: Path
    """Results root (``results/NAME``)."""
    workers: int = 1
    """Trials at once."""
    threads: int = 1
    """torch threads per trial (workers x threads should not exceed the cores)."""
    backend: str = "local"
    """``local`` (process pool on this machine) or ``ray``."""
    address: str | None = None
    """Ray cluster address (``auto``, ``ray://host:10001``); ``None`` starts a local Ray."""
    methods_module: str = "methods"
    """Module with ``REGISTRY`` and ``make_method``."""
    tensorboard: bool = False
    """Ask methods for TensorBoard logs."""
    save_every: int = 0
    """Resumable trials also save their state every this many steps (0: only when stopped)."""
    provenance: Mapping[str, Any] = field(default_factory=dict)
    """Recorded in every ``trial.json``: protocol file, command, git commit."""


@dataclass
class Summary:
    """What a run did, by trial id."""

    skipped: list[Trial] = field(default_factory=list)
    """Already done before this run."""
    done: list[Trial] = field(default_factory=list)
    """Finished in this run."""
    failed: dict[str, tuple[Trial, str]] = field(default_factory=dict)
    """Trial id -> (trial, one-line error)."""
    interrupted: dict[str, tuple[Trial, str]] = field(default_factory=dict)
    """Trial id -> (trial, where its state is saved): stopped by a signal, resumed by a rerun."""
    elsewhere: dict[str, tuple[Trial, str]] = field(default_factory=dict)
    """Trial id -> (trial, "host pid" of the process holding its folder): another run's, left alone."""

    @property
    def ok(self) -> bool:
        """Every trial finished: none failed or was interrupted."""
        return not self.failed and not self.interrupted

    def lines(self) -> list[str]:
        """Human summary."""
        out = [f"{len(self.done)} done, {len(self.skipped)} already done, {len(self.failed)} failed"]
        if self.interrupted:
            out[0] += f", {len(self.interrupted)} interrupted (rerun the same command to resume them)"
        if self.elsewhere:
            out[0] += f", {len(self.elsewhere)} left to another run writing them"
        for trial, error in self.failed.values():
            out.append(f"  FAILED {trial.method} seed {trial.seed}: {error}")
        for trial, where in self.interrupted.values():
            out.append(f"  interrupted {trial.method} seed {trial.seed}: {where}")
        for trial, holder in self.elsewhere.values():
            out.append(f"  elsewhere {trial.method} seed {trial.seed}: run by host pid {holder}")
        return out


class ConflictError(ValueError):
    """A trial folder holds a finished trial, or a saved training state, of other settings (a different id)."""


def pending(trials: Sequence[Trial], out: Path) -> tuple[list[Trial], list[Trial]]:
    """Split ``trials`` into (to run, already done); a done trial with another id is a conflict, and so is a
    stopped one with another id whose training state is saved.

    :raises ConflictError: rather than overwrite a finished result, or a resumable state, of other settings.
    """
    todo, done = [], []
    for trial in trials:
        record = store.read_json(out / trial.relpath / store.TRIAL_FILE) or {}
        if record.get("status") == "done":
            if record.get("id") != trial.id:
                raise ConflictError(
                    f"{out / trial.relpath / store.TRIAL_FILE}: id: holds finished trial {record.get('id')} "
                    f"made with other settings than {trial.id}; use another --out or delete that folder"
                )
            done.append(trial)
        else:
            if record.get("id") not in (None, trial.id) and _saved_state(out / trial.relpath):
                raise ConflictError(
                    f"{out / trial.relpath}: holds the saved training state of trial {record.get('id')} "
                    f"(other settings than {trial.id}), which a rerun of its own command resumes; use another "
                    "--out, or delete that folder's work/ to start this one"
                )
            todo.append(trial)
    return todo, done


def _saved_state(folder: Path) -> bool:
    """Whether the trial folder holds a saved training state (in the worker's ``work/``)."""
    from methods import state
    from protocols.worker import WORK

    return state.saved_progress(folder / WORK) is not None


def run(trials: Sequence[Trial], options: RunOptions, progress_stream: IO[str] | None = None) -> Summary:
    """Run every trial of ``trials`` that is not done yet; see the module docstring."""
    todo, done = pending(trials, options.out)  # done trials are only read: they are neither locked nor written
    with store.trial_locks(options.out, [t.relpath for t in todo]) as busy:
        elsewhere = [t for t in todo if t.relpath in busy]
        todo, finished = pending([t for t in todo if t.relpath not in busy], options.out)  # again, under the lock
        done += finished
        if elsewhere and not todo:
            holders = ", ".join(sorted(set(busy.values())))
            raise store.FolderBusy(
                f"{options.out}: another run (host pid: {holders}) is writing the trials left to run here "
                f"({len(elsewhere)}); wait for it, or run other methods or seeds"
            )
        for trial in todo:
            store.mark_queued(options.out / trial.relpath, identity(trial))
        summary = Summary(skipped=done, elsewhere={t.id: (t, busy[t.relpath]) for t in elsewhere})
        progress = Progress(len(trials) - len(elsewhere), len(done), progress_stream)
        try:
            if options.backend == "local":
                from protocols.local import run_local

                run_local(todo, options, summary, progress)
            elif options.backend == "ray":
                from protocols.ray_backend import run_ray

                run_ray(todo, options, summary, progress)
            else:
                raise ValueError(f"--backend: unknown backend {options.backend!r} (local or ray)")
        finally:
            progress.close()
    return summary


def identity(trial: Trial) -> dict[str, Any]:
    """What the runner's own records of a trial (queued, failed before it began) say it is."""
    return {"id": trial.id, "method": trial.method, "seed": trial.seed, "settings": trial.settings}


def make_job(trial: Trial, folder: Path, options: RunOptions) -> Job:
    return Job(
        trial=trial,
        folder=str(folder),
        threads=options.threads,
        methods_module=options.methods_module,
        tensorboard=options.tensorboard,
        save_every=options.save_every,
        provenance=options.provenance,
    )


def conclude(trial: Trial, folder: Path, summary: Summary, progress: Progress, death: str | None) -> None:
    """Record the outcome of a trial whose process has ended (``death``: why, if it did not exit cleanly)."""
    record = store.read_json(folder / store.TRIAL_FILE) or {}
    status = record.get("status")
    if status == "done" and record.get("id") == trial.id:
        summary.done.append(trial)
    elif status == "interrupted" and record.get("id") == trial.id:
        summary.interrupted[trial.id] = (trial, str(record.get("error", "interrupted")))
    else:
        if status != "failed" or record.get("id") != trial.id:
            record.update(
                {
                    **identity(trial),
                    "status": "failed",
                    "error": death or "the trial process ended without recording an outcome",
                    "traceback": record.get("traceback", ""),
                }
            )
            store.atomic_write_json(folder / store.TRIAL_FILE, record)
        summary.failed[trial.id] = (trial, str(record.get("error", "failed")))
        status = "failed"
    progress.finished(trial, str(status))
