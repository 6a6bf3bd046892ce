"""Read a results store into tidy pandas tables, and into rliable-style arrays for the statistics."""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from protocols import store

TRIAL_COLUMNS = (
    "method",
    "seed",
    "status",
    "id",
    "protocol",
    "total_steps",
    "env_steps",
    "final_success",
    "wall_time_s",
    "checkpoints",
    "policy_file",
    "policy_class",
    "git_commit",
    "host",
    "cpu",
    "threads",
    "versions",
    "command",
    "error",
    "config",
    "method_module",
    "method_sha256",
)
"""Columns of the trials table (one row per trial folder); ``method_module`` and ``method_sha256`` are
set for a method from outside the suite (``methods.add_methods``): its module and that file's SHA-256."""


def method_order(methods: Sequence[str], records: Sequence[Mapping[str, Any]] = ()) -> list[str]:
    """``methods`` in the order their protocols list them (``paper``'s is Fig. 1(d)'s), those of no
    protocol after them, alphabetically. A trial's record says its protocol's order (``protocol_methods``);
    a record from before it did names its protocol, whose shipped file gives the order (read as text:
    the report imports no method)."""
    order: list[str] = []
    for record in records:
        listed = record.get("protocol_methods")
        if not isinstance(listed, list):
            listed = _shipped_order(str(record.get("protocol", "")))
        order += [m for m in listed if m in methods and m not in order]
    return order + sorted(set(methods) - set(order))


@functools.cache
def _shipped_order(name: str) -> list[str]:
    """The methods of the shipped protocol ``name`` (in ``protocols/`` or a folder of it, such as
    ``reference/``), in its order; none if there is no such file."""
    from protocols.spec import load_protocol, shipped

    paths = shipped(name)
    if not paths:
        return []
    try:
        return [m.name for m in load_protocol(paths[0]).methods]
    except ValueError:
        return []


def load_store(root: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(trials, evals)``: one row per trial folder, and one row per checkpoint with method and seed.

    :raises FileNotFoundError: when ``root`` is not a folder or holds no trial.
    """
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such results folder")
    states = store.scan(root)
    if not states:
        raise FileNotFoundError(f"{root}: no trial in this folder (expected METHOD/seed-S/trial.json)")
    trial_rows, eval_frames = [], []
    for state in states:
        record = dict(state.record)
        settings = record.get("settings", {})
        versions = record.get("versions", {})
        row = {key: record.get(key) for key in TRIAL_COLUMNS}
        row.update(
            method=state.method,
            seed=state.seed,
            status=state.status,
            total_steps=settings.get("budget", {}).get("total_steps"),
            config=settings.get("config", {}),
            method_module=settings.get("module") or None,
            method_sha256=(record.get("method_source") or {}).get("sha256") or None,
            versions=", ".join(f"{k} {v}" for k, v in versions.items()) if versions else None,
        )
        trial_rows.append(row)
        evals = pd.DataFrame(store.read_evals(state.path / store.EVALS_FILE))
        if not evals.empty:
            for column in evals.columns:
                if column != "stage":
                    evals[column] = pd.to_numeric(evals[column], errors="coerce")
            evals.insert(0, "seed", state.seed)
            evals.insert(0, "method", state.method)
            evals["status"] = state.status
            eval_frames.append(evals)
    trials = pd.DataFrame(trial_rows, columns=list(TRIAL_COLUMNS))
    columns = ["method", "seed", *store.EVALS_HEADER, "status"]
    evals_all = pd.concat(eval_frames, ignore_index=True) if eval_frames else pd.DataFrame(columns=columns)
    order = method_order(trials["method"].unique().tolist(), [s.record for s in states])
    trials["method"] = pd.Categorical(trials["method"], categories=order, ordered=True)
    trials = trials.sort_values(["method", "seed"]).reset_index(drop=True)
    return trials, evals_all


def final_scores(trials: pd.DataFrame, evals: pd.DataFrame, finished_only: bool = True) -> dict[str, np.ndarray]:
    """``{method: (runs, 1)}`` success of the last evaluation of each (finished) trial, in figure order."""
    scores: dict[str, np.ndarray] = {}
    for method in trials["method"].cat.categories:
        chosen = trials[(trials["method"] == method) & ((trials["status"] == "done") | (not finished_only))]
        values = []
        for seed in chosen["seed"]:
            rows = evals[(evals["method"] == method) & (evals["seed"] == seed)]
            if not rows.empty:
                values.append(float(rows.sort_values("step")["success"].iloc[-1]))
        scores[str(method)] = np.asarray(values, dtype=float).reshape(-1, 1)
    return scores


def curves(evals: pd.DataFrame, method: str, column: str = "success") -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of one method's ``column`` (the score, or a diagnostic): ``(checkpoints,)`` and
    ``(runs, checkpoints)``, NaN where a run has no evaluation at that step."""
    rows = evals[evals["method"] == method]
    if rows.empty:
        return np.zeros(0), np.zeros((0, 0))
    table = rows.pivot_table(index="seed", columns="step", values=column, aggfunc="last")
    return table.columns.to_numpy(dtype=float), table.to_numpy(dtype=float)
