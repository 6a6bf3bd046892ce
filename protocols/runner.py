"""The runner: a protocol's trials on a local process pool or as Ray tasks, into one results store.

Finished trials (``trial.json`` with ``status = "done"`` and the same id) are skipped; every other trial
(never run, failed, or interrupted by a kill) runs again: from the start, or from the training state that
a resumable method saved when SIGTERM or SIGINT stopped it (the DDPG+HER family; its rows up to that
state are kept). A trial that fails is recorded with its
traceback and the others go on; :func:`run` returns the summary and the CLI exits non-zero if any failed.

Every trial to run is ``queued`` in the store from the start of the run; it is printed as started, and
``running`` in the store, only once a worker has begun it (the local backend: when the trial process has
written its record; Ray: when the task's first message comes back from its worker).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from protocols import store
from protocols.trials import Trial
from protocols.worker import Job, run_trial, thread_env

POLL_S = 0.5
"""How often the local backend looks at its trial processes."""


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

    @property
    def ok(self) -> bool:
        """Every trial finished: none failed or was interrupted."""
        return not self.failed and not self.interrupted

    def lines(self) -> list[str]:
        """Human summary."""
        out = [f"{len(self.done)} done, {len(self.skipped)} already done, {len(self.failed)} failed"]
        if self.interrupted:
            out[0] += f", {len(self.interrupted)} interrupted (rerun the same command to resume them)"
        for trial, error in self.failed.values():
            out.append(f"  FAILED {trial.method} seed {trial.seed}: {error}")
        for trial, where in self.interrupted.values():
            out.append(f"  interrupted {trial.method} seed {trial.seed}: {where}")
        return out


class ConflictError(ValueError):
    """A trial folder holds a finished trial with other settings (a different id)."""


def pending(trials: Sequence[Trial], out: Path) -> tuple[list[Trial], list[Trial]]:
    """Split ``trials`` into (to run, already done); a done trial with another id is a conflict.

    :raises ConflictError: rather than overwrite a finished result made with other settings.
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
            todo.append(trial)
    return todo, done


class Progress:
    """One bar for the protocol and one per running trial (tqdm on a terminal, plain lines otherwise)."""

    def __init__(self, total: int, initial: int, stream: IO[str] | None = None) -> None:
        self.stream = stream or sys.stderr
        self.bars_enabled = self.stream.isatty()
        self.total = total
        self.count = initial
        self._bars: dict[str, Any] = {}
        self._seen: dict[str, int] = {}
        self._overall: Any = None
        if self.bars_enabled:
            from tqdm import tqdm

            self._overall = tqdm(
                total=total, initial=initial, desc="protocol", unit="trial", position=0, file=self.stream
            )

    def started(self, trial: Trial) -> None:
        """A trial began."""
        if self.bars_enabled:
            from tqdm import tqdm

            taken = {abs(bar.pos) for bar in self._bars.values()}
            position = next(p for p in range(1, len(taken) + 2) if p not in taken)
            self._bars[trial.id] = tqdm(
                total=trial.total_steps,
                desc=f"{trial.method} s{trial.seed}",
                unit="step",
                position=position,
                file=self.stream,
                leave=False,
            )
        else:
            self._line(f"start {trial.method} seed {trial.seed} ({trial.id})")

    def checkpoint(self, trial: Trial, step: int, success: float | None) -> None:
        """A trial wrote an evaluation row."""
        if self._seen.get(trial.id) == step:
            return
        self._seen[trial.id] = step
        text = "" if success is None else f"success {success:.2f}"
        bar = self._bars.get(trial.id)
        if bar is not None:
            bar.update(max(0, min(step, trial.total_steps) - bar.n))
            bar.set_postfix_str(text)
        else:
            self._line(f"  {trial.method} seed {trial.seed}: step {step}/{trial.total_steps} {text}")

    def finished(self, trial: Trial, status: str) -> None:
        """A trial ended."""
        self.count += 1
        bar = self._bars.pop(trial.id, None)
        if bar is not None:
            bar.close()
        if self._overall is not None:
            self._overall.update(1)
        else:
            self._line(f"{status} {trial.method} seed {trial.seed} [{self.count}/{self.total}]")

    def close(self) -> None:
        """Close every bar."""
        for bar in self._bars.values():
            bar.close()
        if self._overall is not None:
            self._overall.close()

    def _line(self, text: str) -> None:
        print(text, file=self.stream, flush=True)


def run(trials: Sequence[Trial], options: RunOptions, progress_stream: IO[str] | None = None) -> Summary:
    """Run every trial of ``trials`` that is not done yet; see the module docstring."""
    with store.run_lock(options.out):
        todo, done = pending(trials, options.out)
        for trial in todo:
            store.mark_queued(options.out / trial.relpath, _identity(trial))
        summary = Summary(skipped=done)
        progress = Progress(len(trials), len(done), progress_stream)
        try:
            if options.backend == "local":
                _run_local(todo, options, summary, progress)
            elif options.backend == "ray":
                _run_ray(todo, options, summary, progress)
            else:
                raise ValueError(f"--backend: unknown backend {options.backend!r} (local or ray)")
        finally:
            progress.close()
    return summary


def _identity(trial: Trial) -> dict[str, Any]:
    """What the runner's own records of a trial (queued, failed before it began) say it is."""
    return {"id": trial.id, "method": trial.method, "seed": trial.seed, "settings": trial.settings}


def _job(trial: Trial, folder: Path, options: RunOptions) -> Job:
    return Job(
        trial=trial,
        folder=str(folder),
        threads=options.threads,
        methods_module=options.methods_module,
        tensorboard=options.tensorboard,
        provenance=options.provenance,
    )


def _conclude(trial: Trial, folder: Path, summary: Summary, progress: Progress, death: str | None) -> None:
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
                    **_identity(trial),
                    "status": "failed",
                    "error": death or "the trial process ended without recording an outcome",
                    "traceback": record.get("traceback", ""),
                }
            )
            store.atomic_write_json(folder / store.TRIAL_FILE, record)
        summary.failed[trial.id] = (trial, str(record.get("error", "failed")))
        status = "failed"
    progress.finished(trial, str(status))


def _set_pdeathsig() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Have the kernel SIGKILL this trial process when the runner dies (Linux), so no orphan trains on."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _death(returncode: int) -> str:
    if returncode < 0:
        return f"trial process killed by signal {-returncode} ({signal.Signals(-returncode).name})"
    return f"trial process exited with code {returncode}"


STOP_WAIT_S = 300.0
"""How long an interrupted runner waits for its trials to stop (a DDPG+HER trial finishes its cycle, any
due evaluation and saves its state) before it kills them."""


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Make SIGTERM (a scheduler's or ``timeout``'s stop) raise KeyboardInterrupt, as Ctrl-C does, so the
    runner stops its trials cleanly instead of dying (their PDEATHSIG would then kill them unsaved)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_local(todo: Sequence[Trial], options: RunOptions, summary: Summary, progress: Progress) -> None:
    with _sigterm_as_interrupt():
        _run_pool(todo, options, summary, progress)


def _run_pool(todo: Sequence[Trial], options: RunOptions, summary: Summary, progress: Progress) -> None:
    queue = list(todo)
    running: dict[str, tuple[Trial, subprocess.Popen[bytes], IO[bytes]]] = {}
    began: set[str] = set()
    env = {**os.environ, **thread_env(options.threads)}
    cwd = Path.cwd()
    env["PYTHONPATH"] = os.pathsep.join([str(cwd), *filter(None, [os.environ.get("PYTHONPATH")])])
    try:
        while queue or running:
            while queue and len(running) < max(1, options.workers):
                trial = queue.pop(0)
                folder = options.out / trial.relpath
                folder.mkdir(parents=True, exist_ok=True)
                log = (folder / store.LOG_FILE).open("ab")
                process = subprocess.Popen(
                    [sys.executable, "-m", "protocols.worker"],
                    stdin=subprocess.PIPE,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=env,
                    preexec_fn=_set_pdeathsig if sys.platform.startswith("linux") else None,
                    start_new_session=True,  # a terminal's Ctrl-C reaches the runner only; it stops the trials
                )
                assert process.stdin is not None
                process.stdin.write(json.dumps(_job(trial, folder, options).to_json()).encode())
                process.stdin.close()
                running[trial.id] = (trial, process, log)
            time.sleep(POLL_S)
            for trial_id, (trial, process, trial_log) in list(running.items()):
                folder = options.out / trial.relpath
                returncode = process.poll()  # before the record: the record of an ended process is its last
                record = store.read_json(folder / store.TRIAL_FILE) or {}
                if trial_id not in began and record.get("pid") == process.pid:  # its worker has begun it
                    began.add(trial_id)
                    progress.started(trial)
                rows = store.read_evals(folder / store.EVALS_FILE) if trial_id in began else []
                if rows:
                    progress.checkpoint(trial, int(float(rows[-1]["step"])), float(rows[-1]["success"]))
                if returncode is None:
                    continue
                trial_log.close()
                del running[trial_id]
                clean = returncode == 0 or record.get("status") in ("failed", "interrupted")
                _conclude(trial, folder, summary, progress, None if clean else _death(returncode))
    finally:
        # interrupted: SIGTERM every trial we started (a resumable one saves its state), then wait for them
        for _trial, process, _log in running.values():
            process.terminate()
        deadline = time.time() + STOP_WAIT_S
        for _trial, process, trial_log in running.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=max(0.0, deadline - time.time()))
            if process.poll() is None:
                process.kill()
            trial_log.close()


def _ray_trial(job_json: Mapping[str, Any]) -> Iterator[dict[str, Any]]:
    """Body of a Ray task, a generator: first where and when a worker began the trial (``host``, ``pid``,
    ``started_at``), then, once it ran in a scratch folder on its node, its files' bytes (``files``).

    The worker process goes on to its next trial: what this one held (a replay buffer) is freed first."""
    yield {"host": socket.gethostname(), "pid": os.getpid(), "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    with tempfile.TemporaryDirectory(prefix="tatd-trial-") as scratch:
        job = Job.from_json({**job_json, "folder": scratch})
        for key, value in thread_env(job.threads).items():
            os.environ[key] = value
        log_path = Path(scratch) / store.LOG_FILE
        with log_path.open("w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            run_trial(job)
        files = {}
        for path in Path(scratch).iterdir():
            if path.is_file() and not path.name.startswith("."):
                files[path.name] = path.read_bytes()
    gc.collect()  # the trial's objects, cycles included, before the next trial in this process allocates its own
    yield {"files": files}


def _commit_files(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write a Ray trial's files into the store atomically, ``trial.json`` last."""
    for name in sorted(files, key=lambda n: n == store.TRIAL_FILE):
        store.atomic_write_bytes(folder / name, files[name])


def _run_ray(todo: Sequence[Trial], options: RunOptions, summary: Summary, progress: Progress) -> None:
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
        tasks = {remote(_job(t, options.out / t.relpath, options).to_json()): t for t in todo}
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
                record = store.read_json(folder / store.TRIAL_FILE) or {}  # the queued one: its runner, previous
                store.atomic_write_json(folder / store.TRIAL_FILE, {**record, "status": "running", **message})
                progress.started(trial)
                waiting.append(task)
                continue
            if death is None:
                _commit_files(folder, message.get("files", {}))
            _conclude(trial, folder, summary, progress, death)
    finally:
        if started_here:
            ray.shutdown()
