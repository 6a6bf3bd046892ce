"""The runner's Ray backend: one Ray task per trial. Where the node sees the store itself (a filesystem every
node shares: the trial's ``trial.json`` holds the ``queue_id`` the runner queued it with), the trial runs in
its store folder, as a local one does, so a SIGTERM-ed trial keeps its state there and a rerun resumes it;
elsewhere it runs in a scratch folder on its node, and its files are sent back to the store at its end."""

from __future__ import annotations

import contextlib
import gc
import os
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from protocols import store
from protocols.progress import Progress
from protocols.runner import RunOptions, Summary, conclude, make_job
from protocols.trials import Trial
from protocols.worker import Job, run_trial, thread_env

LOST_STATE = (
    "; its state was saved in the Ray node's scratch folder, which is gone: a rerun starts it over (on a store "
    "that every node shares, trials run in place and a rerun resumes them)"
)


def sees_store(folder: Path, queue_id: str) -> bool:
    """Whether this process sees the store's trial ``folder`` itself: its ``trial.json`` is the one the
    runner queued the trial with (``queue_id``), not a folder of the same name on another filesystem."""
    record = store.read_json(folder / store.TRIAL_FILE) or {}
    return bool(queue_id) and record.get("queue_id") == queue_id


def _run_logged(job: Job, append: bool) -> str:
    for key, value in thread_env(job.threads).items():
        os.environ[key] = value
    with (
        (Path(job.folder) / store.LOG_FILE).open("a" if append else "w") as log,
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        return run_trial(job)


def mark_running(folder: Path, began: Mapping[str, Any]) -> None:
    """Mark the queued trial in ``folder`` running where a worker ``began`` it, keeping its runner and
    previous attempt."""
    record = store.read_json(folder / store.TRIAL_FILE) or {}
    store.atomic_write_json(folder / store.TRIAL_FILE, {**record, "status": "running", **began})


def _run_in_scratch(job_json: Mapping[str, Any]) -> dict[str, bytes]:
    """Run the trial in a scratch folder; its files' bytes (a stopped one's record saying its state is gone)."""
    with tempfile.TemporaryDirectory(prefix="tatd-trial-") as scratch:
        if _run_logged(Job.from_json({**job_json, "folder": scratch}), append=False) == "interrupted":
            record = store.read_json(Path(scratch) / store.TRIAL_FILE) or {}
            record.pop("saved_state", None)
            record["error"] = str(record.get("error", "interrupted")) + LOST_STATE
            store.atomic_write_json(Path(scratch) / store.TRIAL_FILE, record)
        return {p.name: p.read_bytes() for p in Path(scratch).iterdir() if p.is_file() and not p.name.startswith(".")}


def _ray_trial(job_json: Mapping[str, Any], queue_id: str) -> Iterator[dict[str, Any]]:
    """Body of a Ray task, a generator: first where and when a worker began the trial (``host``, ``pid``,
    ``started_at``, and ``in_place`` where it runs in the store itself, whose ``trial.json`` it then marks
    running), then, once the trial ended: in place, ``{"in_place": True}``; in a scratch folder on its node,
    its files' bytes (``files``).

    The worker process goes on to its next trial: what this one held (a replay buffer) is freed first."""
    began = {"host": socket.gethostname(), "pid": os.getpid(), "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    folder = Path(job_json["folder"])
    ended: dict[str, Any]
    if sees_store(folder, queue_id):
        mark_running(folder, began)
        yield {**began, "in_place": True}
        _run_logged(Job.from_json(job_json), append=True)
        ended = {"in_place": True}
    else:
        yield began
        ended = {"files": _run_in_scratch(job_json)}
    gc.collect()  # the trial's objects, cycles included, before the next trial in this process allocates its own
    yield ended


def _commit_files(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write a Ray trial's files into the store atomically, ``trial.json`` last."""
    for name in sorted(files, key=lambda n: n == store.TRIAL_FILE):
        store.atomic_write_bytes(folder / name, files[name])


def run_ray(todo: Sequence[Trial], options: RunOptions, summary: Summary, progress: Progress) -> None:
    import ray

    started_here = False
    if not ray.is_initialized():
        root = str(Path(__file__).resolve().parent.parent)
        runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join([root, str(Path.cwd())])}}
        ray.init(
            address=options.address,
            runtime_env=runtime_env,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
        started_here = True
    try:
        # no max_calls=1: a worker process runs one trial after another, so torch, SB3 and MuJoCo are
        # imported once per worker, not once per trial (every trial is seeded anew; its results are the same)
        remote: Callable[..., Any] = ray.remote(num_cpus=options.threads, max_retries=0)(_ray_trial).remote
        # one generator per trial (queued in the store): its first message says a worker began it
        tasks = {}
        for t in todo:
            folder = (options.out / t.relpath).resolve()  # the same path on every node that shares the store
            queued = store.read_json(folder / store.TRIAL_FILE) or {}
            tasks[remote(make_job(t, folder, options).to_json(), str(queued.get("queue_id", "")))] = t
        began: set[str] = set()
        waiting = list(tasks)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            task: Any = ready[0]
            trial = tasks[task]
            folder = options.out / trial.relpath
            death = None
            message: dict[str, Any] = {}
            try:
                reply: Any = ray.get(next(task))
                message = reply
            except StopIteration:
                death = "ray task ended without the trial's files"
            except Exception as exc:  # the task or its worker process died
                death = f"ray task failed: {type(exc).__name__}: {' '.join(str(exc).split())[:500]}"
            if "files" not in message and death is None and trial.id not in began:
                began.add(trial.id)
                if not message.get("in_place"):  # marked running here, for the worker cannot write the store
                    mark_running(folder, message)
                progress.started(trial)
                waiting.append(task)
                continue
            if death is None:
                _commit_files(folder, message.get("files", {}))
            conclude(trial, folder, summary, progress, death)
    finally:
        if started_here:
            ray.shutdown()
