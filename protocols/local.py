"""The runner's local backend: one process per trial (``python -m protocols.worker``), ``workers`` at once,
with SIGTERM turned into a clean stop that lets every trial save its state."""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from protocols import store
from protocols.progress import Progress
from protocols.runner import RunOptions, Summary, conclude, make_job
from protocols.trials import Trial
from protocols.worker import thread_env

POLL_S = 0.5
"""How often the local backend looks at its trial processes."""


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


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Ignore SIGTERM and SIGINT while the runner waits for its trials to save their state: a second signal
    (``timeout`` and its parent both signalling, Ctrl-C pressed twice) must not end the runner then, since
    its trials die with it (PDEATHSIG) before their state is saved."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run_local(todo: Sequence[Trial], options: RunOptions, summary: Summary, progress: Progress) -> None:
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
                process.stdin.write(json.dumps(make_job(trial, folder, options).to_json()).encode())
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
                conclude(trial, folder, summary, progress, None if clean else _death(returncode))
    finally:
        # interrupted: SIGTERM every trial we started (a resumable one saves its state), then wait for them,
        # deaf to further signals until they have
        with _signals_held():
            for _trial, process, _log in running.values():
                process.terminate()
            deadline = time.time() + STOP_WAIT_S
            for _trial, process, trial_log in running.values():
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=max(0.0, deadline - time.time()))
                if process.poll() is None:
                    process.kill()
                trial_log.close()
