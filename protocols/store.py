"""The results store: ``results/NAME/METHOD/seed-S/{trial.json, evals.csv, policy.*, train.log}``.

Every file is written atomically (a temporary file in the same folder, fsync, then ``os.replace``), so a
run killed at any moment, even with ``kill -9``, leaves either the old or the new version, never half of
one. ``trial.json`` is written last when a trial finishes: a trial is done exactly when its ``trial.json``
says ``status = "done"``, and everything it points to exists by then. Before that it says ``queued`` (in a
live run's queue: the runner's record, :func:`mark_queued`), then ``running`` from the moment a worker
begins the trial.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
import socket
import tempfile
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

TRIAL_FILE = "trial.json"
EVALS_FILE = "evals.csv"
LOG_FILE = "train.log"
POLICY_STEM = "policy"
LOCK_FILE = ".lock"
FILMSTRIP_FILE = "filmstrip.npz"
"""Frames of a trial's policy (``tatd probe film``): ``frames`` (N x H x W x 3 uint8), ``steps``, ``note``."""
EPISODES_FILE = "episodes.csv"
"""A Fetch policy's evaluation episodes, one row each (``tatd probe episodes``)."""
CUBES_FILE = "probe.csv"
"""A two-cube policy on A1 goals, A2 goals and placed starts (``tatd probe cubes``)."""
PROBE_FILES = (FILMSTRIP_FILE, EPISODES_FILE, CUBES_FILE)
"""What probes store beside a trial's policy; a new attempt of the trial removes them with the policy."""

EVAL_COLUMNS = (
    "step",
    "wall_time_s",
    "success",
    "success_stage",
    "delta",
    "stage",
    "mean_return",
    "mean_return_stage",
    "eval_time_s",
)
"""Scores of ``evals.csv``: one row per checkpoint (success at the protocol's delta on its eval task,
success on the current stage at its current delta)."""

_EVAL_DIAGNOSTICS = ("final_distance", "success_5cm", "dist_cube1", "dist_cube2", "moved_cube2")
TRAINING_COLUMNS = (
    "train_success",
    "train_moved_cube2",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "noise_eps",
    "random_eps",
    "target_noise",
    "air_cap",
    "twin_min",
)
"""Columns of an ``evals.csv`` row that the training side reports (``train/...`` in TensorBoard; the rest of
the row is the runner's evaluation, ``eval/...``)."""
DIAGNOSTIC_COLUMNS = (
    *_EVAL_DIAGNOSTICS,
    *(f"{k}_stage" for k in _EVAL_DIAGNOSTICS),
    "success_delta_stage",
    *TRAINING_COLUMNS,
)
"""Diagnostics that follow the scores in ``evals.csv``, never scores themselves: the evaluation's
``protocols.evaluation.CHECKPOINT_KEYS`` beyond success and return and the suite's task family's (the cube
distances of ``envs.two_cube.episode_diagnostics``; empty on other envs), on the eval task, then ``_stage``,
the stage's success at the curriculum's current delta (curricula only), and the training side's last
statistics (empty where a method has none), then the exploration in use (the ``explore_delta`` lever
only). Another family's diagnostics follow them, named as it names them."""

EVALS_HEADER = (*EVAL_COLUMNS, *DIAGNOSTIC_COLUMNS)
"""The header of ``evals.csv``."""

STATUSES = ("done", "running", "queued", "interrupted", "failed", "pending")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_out_folder(out: Path, flag: str = "--out", writable: bool = True) -> None:
    """Refuse an output folder that is not a folder and cannot be made one (a file in its place or among its
    parents, or, with ``writable``, no write access), before anything is computed or made: one ``ValueError``
    line. ``writable=False`` is for a command that only reads it (``tatd run --dry-run``)."""
    existing = next((p for p in (out, *out.parents) if p.exists()), None)
    if existing is None or not existing.is_dir():
        raise ValueError(f"{flag}: {existing if existing is not None else out} is not a folder")
    if writable and not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{flag}: {existing} is not writable")


def check_out_file(out: Path, flag: str = "--out") -> None:
    """Refuse an output file that cannot be written (a folder in its place, a file among its parents, no write
    access), before anything is computed: one ``ValueError`` line. Missing parent folders are made on writing."""
    if out.is_dir():
        raise ValueError(f"{flag}: {out} is a folder, not a file")
    check_out_folder(out.parent, flag)


def atomic_write_text(path: Path, text: str) -> None:
    """Atomic :func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Atomic, indented JSON."""
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def evals_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """The text of ``evals.csv`` for ``rows``: :data:`EVALS_HEADER`, then any other diagnostic a task family
    reported, in the order first seen (missing values are empty cells)."""
    header = [*EVALS_HEADER]
    for row in rows:
        header += [k for k in row if k not in header]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=header, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in header})
    return buffer.getvalue()


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON in ``path``, or ``None`` when it is missing (atomic writes mean it is never partial).

    :raises ValueError: naming ``path``, when it is not JSON (a file edited or copied by hand)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None


def read_evals(path: Path) -> list[dict[str, str]]:
    """Rows of an ``evals.csv`` (strings; empty list when missing)."""
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            return list(csv.DictReader(handle))
    except FileNotFoundError:
        return []


def parse_row(row: Mapping[str, str]) -> dict[str, Any]:
    """A row of :func:`read_evals` with numbers as numbers (int where exact) and empty cells as ``None``."""
    out: dict[str, Any] = {}
    for key, text in row.items():
        value: Any = text if text != "" else None
        for kind in (int, float):
            try:
                value = kind(text)
                break
            except (TypeError, ValueError):
                continue
        out[key] = value
    return out


@dataclass(frozen=True)
class TrialState:
    """What the store says about one trial folder."""

    path: Path
    """The ``METHOD/seed-S`` folder."""
    method: str
    """Method name."""
    seed: int
    """Training seed."""
    status: str
    """done, running, queued (waiting for a worker), interrupted (was running or queued, and its process or
    its runner is gone), failed or pending."""
    record: Mapping[str, Any]
    """The ``trial.json`` content (empty when pending)."""
    last_step: int
    """Step of the last evaluation row (0 when none)."""
    last_success: float | None
    """Success of the last evaluation row."""


def pid_alive(pid: int) -> bool:
    """Whether a process with ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _alive(where: Mapping[str, Any]) -> bool:
    """Whether the process at ``where`` (``host`` and ``pid``) may still live: only one on this host is checked."""
    pid = where.get("pid")
    return where.get("host") != socket.gethostname() or not isinstance(pid, int) or pid_alive(pid)


def last_attempt(record: Mapping[str, Any]) -> Mapping[str, Any]:
    """What the last attempt that a worker began recorded: ``record`` itself, or, where the runner wrote
    ``record`` since (a queued trial, one that failed before a worker began it, one running on Ray), its
    ``previous``; empty when no attempt began."""
    return (record.get("previous") or {}) if "runner" in record else record


def mark_queued(folder: Path, record: Mapping[str, Any]) -> None:
    """Write ``record`` (a trial's id, method, seed and settings) to the ``trial.json`` in ``folder`` as
    ``queued`` by this process (its ``runner``), keeping what the last attempt that began left there under
    ``previous``: the next attempt's number, and whether its saved state is this trial's, come from it.
    ``queue_id`` is new with every call: a Ray worker that reads it back sees this store itself."""
    old = read_json(folder / TRIAL_FILE) or {}
    queued = {
        **record,
        "status": "queued",
        "queued_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "queue_id": uuid.uuid4().hex,
        "runner": {"host": socket.gethostname(), "pid": os.getpid()},
    }
    if last_attempt(old):
        queued["previous"] = dict(last_attempt(old))
    atomic_write_json(folder / TRIAL_FILE, queued)


def trial_state(folder: Path) -> TrialState:
    """The state of the trial in ``folder`` (``.../METHOD/seed-S``)."""
    record = read_json(folder / TRIAL_FILE) or {}
    rows = read_evals(folder / EVALS_FILE)
    status = str(record.get("status", "pending"))
    if status in ("queued", "running") and not (_alive(record) and _alive(record.get("runner") or {})):
        status = "interrupted"
    last = rows[-1] if rows else {}
    seed_text = folder.name.removeprefix("seed-")
    return TrialState(
        path=folder,
        method=str(record.get("method", folder.parent.name)),
        seed=int(record.get("seed", seed_text if seed_text.isdigit() else -1)),
        status=status,
        record=record,
        last_step=int(float(last["step"])) if last.get("step") else 0,
        last_success=float(last["success"]) if last.get("success") else None,
    )


def filmed_trial(root: Path, method: str) -> TrialState | str:
    """The trial whose policy the report's filmstrip shows: of ``method``'s finished trials in the store
    ``root`` that recorded a policy file, the one with the highest last success, then the lowest seed; or
    a line saying why there is none. ``tatd probe film`` films it and the report reads it, by this one rule."""
    done = [s for s in scan(root) if s.method == method and s.status == "done"]
    if not done:
        return f"no finished {method} trial"
    with_policy = [s for s in done if s.record.get("policy_file") and s.record.get("policy_class")]
    if not with_policy:
        return f"no finished {method} trial recorded a policy file"
    return min(with_policy, key=lambda s: (-(s.last_success or 0.0), s.seed))


def scan(root: Path) -> list[TrialState]:
    """Every trial folder under a results root (``root/METHOD/seed-S``), sorted by method and seed."""
    folders = sorted(p.parent for p in root.glob(f"*/seed-*/{TRIAL_FILE}"))
    states = [trial_state(f) for f in folders]
    return sorted(states, key=lambda s: (s.method, s.seed))


class FolderBusy(RuntimeError):
    """Another live ``tatd`` process holds the lock of every trial folder a run would write."""


def _holder(handle: IO[str]) -> str:
    handle.seek(0)
    return handle.read().strip() or "unknown"


def _lock(folder: Path) -> tuple[IO[str] | None, str]:
    """Lock ``folder``'s ``.lock`` without waiting: (the open file holding the lock, "") or (None, its holder's
    "host pid"). Retried where the file was replaced meanwhile (a run that made the folder removed it), so the
    lock held is always the one at the path.

    :raises ValueError: where the filesystem has no ``flock`` (some cluster mounts): one line saying so.
    """
    while True:
        folder.mkdir(parents=True, exist_ok=True)
        try:
            handle: IO[str] = (folder / LOCK_FILE).open("a+")  # not "w": the holder's "host pid" line stays
        except FileNotFoundError:  # the folder went between mkdir and open
            continue
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(handle)
            handle.close()
            return None, holder
        except OSError as exc:
            handle.close()
            if not (folder / LOCK_FILE).stat().st_size:  # made just now by the open: nothing to leave behind
                (folder / LOCK_FILE).unlink()
            raise ValueError(
                f"{folder}: this filesystem does not lock files (flock: {exc.strerror}); use an --out on one that does"
            ) from None
        try:
            same = os.fstat(handle.fileno()).st_ino == os.stat(folder / LOCK_FILE).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return handle, ""
        handle.close()


@contextlib.contextmanager
def trial_locks(root: Path, relpaths: Sequence[str | Path]) -> Iterator[dict[Path, str]]:
    """Hold an exclusive lock on each trial folder ``root/RELPATH`` (its ``.lock``) that no other live process
    holds, while this run may write there; yield ``{relpath: "host pid"}`` of the folders another process
    holds, which this run must leave alone. The kernel releases a lock when its process ends, even on
    ``kill -9``. So runs of other methods or seeds write into one store side by side (a cluster's array
    jobs, two shells), and a second run of the same trials finds them held.

    Folders made here that the run left holding nothing but the lock (a run with nothing to do, or stopped
    before it queued its trials) are removed again, up to ``root``.

    :raises ValueError: where the filesystem cannot lock files.
    """
    paths = [Path(r) for r in relpaths]
    candidates = [root, *(root / r.parent for r in paths), *(root / r for r in paths)]
    made = [d for d in dict.fromkeys(candidates) if not d.exists()]
    handles: dict[Path, IO[str]] = {}
    busy: dict[Path, str] = {}
    try:
        for relpath in paths:
            handle, holder = _lock(root / relpath)
            if handle is None:
                busy[relpath] = holder
                continue
            handles[relpath] = handle
            handle.truncate(0)
            handle.write(f"{socket.gethostname()} {os.getpid()}\n")
            handle.flush()
        yield busy
    finally:
        for relpath, handle in handles.items():
            folder = root / relpath
            if folder in made and [p.name for p in folder.iterdir()] == [LOCK_FILE]:
                (folder / LOCK_FILE).unlink()
            handle.close()
        for folder in sorted(made, key=lambda d: len(d.parts), reverse=True):
            with contextlib.suppress(OSError):  # not empty (another run's, or this run's results): kept
                folder.rmdir()
