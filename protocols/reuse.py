"""Start a curriculum trial from another trial's stage snapshot, where the two cannot differ before it
(``tatd run --reuse STORE``).

Two trials of one method and seed whose settings differ only in levers that act on later stages alone
(:data:`STAGE_BOUND`: a reset lever of T, a hold for air targets) train the same up to the end of the last
stage before those: the same networks, buffer and random stream, since those levers draw no random numbers
where they cannot act. So the new trial can go on from the old one's snapshot of that stage (``stage_snapshots``)
as from a saved state of its own: the snapshot is linked into its ``work/state``, its evaluation rows up to
the snapshot's step are copied, and its ``trial.json`` says where they came from (``reused``). The runner
then resumes it like any stopped trial (the snapshot's episodes drawn again, under the new trial's levers).
Levers that act on the last stage only once its delta is down to ``delta_end`` (:data:`FINAL_DELTA_BOUND`) leave
that stage alike up to there too, so a trial differing only in them goes on from the last stage's final-delta
snapshot (``stages/T-final_delta``) where the source kept one, and its curve is the source's up to that step.
Written by hand: no library keys a training state by the settings that act up to a stage.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from envs.two_cube import AIR_TARGET_TASKS, GRASPED_START_TASKS, HANDOVER_TASKS
from methods import state
from methods.curriculum import run_stages
from protocols import store
from protocols.trials import Trial
from protocols.worker import WORK

STAGE_BOUND: dict[str, Callable[[Mapping[str, Any], str], tuple[str, ...]]] = {
    "grasped_start": lambda config, task: GRASPED_START_TASKS,
    "handover_start": lambda config, task: HANDOVER_TASKS,
    "air_target": lambda config, task: AIR_TARGET_TASKS,
    "hold_air": lambda config, task: ("T", *(AIR_TARGET_TASKS if config.get("air_target") else ())),
    "relay_share": lambda config, task: ("T", *(AIR_TARGET_TASKS if config.get("air_target") else ())),
    "air_ramp": lambda config, task: ("T",),
    "air_ramp_start": lambda config, task: ("T",),
    "air_relabel": lambda config, task: ("T",),
    "twin_delta": lambda config, task: ("T",),
    "reward_delta": lambda config, task: ("T",),
    "reward_delta_final": lambda config, task: ("T",),
    "delta_hold_level": lambda config, task: run_stages(config.get("stages") or (), task)[-1:],
    "delta_hold_steps": lambda config, task: run_stages(config.get("stages") or (), task)[-1:],
    "delta_final_train": lambda config, task: run_stages(config.get("stages") or (), task)[-1:],
    "action_l2_final": lambda config, task: run_stages(config.get("stages") or (), task)[-1:],
}
"""Settings that act on some tasks only, each with the tasks it acts on under a trial's config and task (the
reset levers draw only on their own tasks' resets; ``twin_delta``, ``reward_delta`` and ``reward_delta_final``
change T's critic targets and rewards only; ``delta_hold_level`` (with ``delta_hold_steps``),
``delta_final_train`` and ``action_l2_final`` act on the last stage the trial trains, its task; ``hold_air`` and
``relay_share`` act where a target is in the air: T, and A2 with ``air_target``). Every other setting counts as
acting on every stage."""


FINAL_DELTA_BOUND = ("delta_final_train", "action_l2_final")
"""Of :data:`STAGE_BOUND`'s settings, those that act on the last stage only from the cycle its delta first comes
down to ``delta_end`` (``Curriculum.at_final_delta``), where ``stage_snapshots`` keeps a state."""


def _by_registry_name(settings: Mapping[str, Any]) -> dict[str, Any]:
    """``settings`` with the method named as the registry names it: an arm's label (``Trial.base``) trains nothing."""
    out = {k: v for k, v in settings.items() if k != "base"}
    out["method"] = settings.get("base") or settings.get("method")
    return out


def differing(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The names in which two trials' ``settings`` differ: a config field by its name, anything else (seed,
    budget, evaluation, the registry's method; not an arm's label) by its key."""
    old, new = _by_registry_name(old), _by_registry_name(new)
    names = [k for k in sorted(set(old) | set(new)) if k != "config" and old.get(k) != new.get(k)]
    old_config, new_config = old.get("config", {}), new.get("config", {})
    names += [k for k in sorted(set(old_config) | set(new_config)) if old_config.get(k) != new_config.get(k)]
    return names


def shared_stages(old: Mapping[str, Any], new: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """The stages (in order) that two trials' ``settings`` train alike, and the names they differ in: the
    stages before the first one that a differing setting acts on, under either trial's config, and where every
    difference is :data:`FINAL_DELTA_BOUND`, the last stage up to its final delta (its snapshot's name,
    ``T-final_delta``). Empty when any difference acts on every stage, or the stages themselves differ."""
    names = differing(old, new)
    configs = (old.get("config", {}), new.get("config", {}))
    if any(name not in STAGE_BOUND for name in names):
        return [], names
    trained = [(settings.get("config", {}), str(settings.get("task", "T"))) for settings in (old, new)]
    acting = {t for name in names for config, task in trained for t in STAGE_BOUND[name](config, task)}
    stages = list(configs[1].get("stages") or ())
    first = next((i for i, stage in enumerate(stages) if stage in acting), len(stages))
    if names and first == len(stages) - 1 and all(name in FINAL_DELTA_BOUND for name in names):
        return [*stages[:first], stages[first] + state.AT_FINAL_DELTA], names  # alike up to its final delta
    return stages[:first], names


def plan(trial: Trial, source: Path, at: str | None = None) -> dict[str, Any]:
    """What :func:`apply` would reuse for ``trial`` from the trial folder ``source`` (``STORE/METHOD/seed-S``):
    its ``reused`` record (the source's folder, id, commit, stage, step, and the settings they differ in). The
    snapshot is the last one the source kept of the stages the two train alike, or with ``at`` that stage's.

    :raises ValueError: (one line) when ``source`` holds no trial, or one whose snapshots this trial cannot
        go on from, or ``at`` names a stage they do not train alike or whose snapshot the source has not kept
        (yet: a source still training reaches it later).
    """
    record = store.read_json(source / store.TRIAL_FILE)
    if not record or "settings" not in record:
        raise ValueError(f"--reuse: {source} holds no trial record")
    stages, names = shared_stages(record["settings"], trial.settings)
    if not stages:
        acting = [n for n in names if n not in STAGE_BOUND] or names
        raise ValueError(
            f"--reuse: {trial.method} seed {trial.seed}: {source} differs in {', '.join(acting)}, which acts from "
            "the first stage on: no stage of it trains as this trial's"
        )
    snapshots = source / WORK / state.SNAPSHOTS
    kept = [s for s in stages if state.saved_progress(snapshots / s) is not None]
    if at is not None:
        if at not in stages:
            raise ValueError(
                f"--reuse-at: {trial.method} seed {trial.seed}: {at} is not a stage it trains as {source} "
                f"(those: {', '.join(stages)})"
            )
        if at not in kept:
            raise ValueError(
                f"--reuse-at: {trial.method} seed {trial.seed}: {source} has no {at} snapshot (yet; it kept "
                f"{', '.join(kept) or 'none'})"
            )
        kept = kept[: kept.index(at) + 1]
    if not kept:
        raise ValueError(
            f"--reuse: {trial.method} seed {trial.seed}: {source} kept no snapshot of {', '.join(stages)} "
            "(stage_snapshots)"
        )
    progress = state.saved_progress(snapshots / kept[-1])
    assert progress is not None  # kept: it has one
    return {
        "store": str(source.resolve()),
        "id": record.get("id"),
        "commit": store.last_attempt(record).get("git_commit"),
        "stages": kept,
        "stage": kept[-1],
        "step": progress["step"],
        "differs_in": names,
    }


def apply(trial: Trial, folder: Path, reused: Mapping[str, Any], identity: Mapping[str, Any]) -> None:
    """Give the trial ``folder`` the snapshot that :func:`plan` found, as its saved state (hard links where the
    file system allows: a state is never written in place), with the snapshots before it, the source's
    evaluation rows up to its step and, written last, a ``trial.json`` (``identity``, status ``interrupted``,
    ``reused``) that a run resumes."""
    source = Path(reused["store"])
    rows = [r for r in store.read_evals(source / store.EVALS_FILE) if int(float(r["step"])) <= reused["step"]]
    folder.mkdir(parents=True, exist_ok=True)
    work, snapshots = folder / WORK, source / WORK / state.SNAPSHOTS
    shutil.rmtree(work, ignore_errors=True)  # what an apply cut before its record may have left
    shutil.copytree(snapshots / reused["stage"] / state.STATE, state.state_dir(work), copy_function=_link_or_copy)
    for stage in reused["stages"]:  # the snapshots up to it, for probes and later reuses of this trial
        shutil.copytree(snapshots / stage, work / state.SNAPSHOTS / stage, copy_function=_link_or_copy)
    store.atomic_write_text(folder / store.EVALS_FILE, store.evals_csv([store.parse_row(r) for r in rows]))
    store.atomic_write_json(
        folder / store.TRIAL_FILE, {**identity, "status": "interrupted", "attempt": 0, "reused": dict(reused)}
    )


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def plans(
    trials: Sequence[Trial], out: Path, reuse: Path, method: str | None = None, at: str | None = None
) -> tuple[list[Trial], list[tuple[Trial, dict[str, Any]]]]:
    """The trials of ``trials`` that have begun in ``out`` and saved a state (they go on from it), and
    :func:`plan` from ``reuse/METHOD/seed-S`` (at stage ``at``, where given) for each of the others (``METHOD``:
    ``method``, else the trial's own label; arms of one protocol can go on from one trial), all checked before
    any is applied. With ``at``, a begun trial must have begun from that stage's snapshot.

    :raises ValueError: when ``reuse`` is no folder, a trial's folder holds another trial, or a plan fails.
    """
    if not reuse.is_dir():
        raise ValueError(f"--reuse: {reuse}: no such results folder")
    begun, planned = [], []
    for trial in trials:
        folder = out / trial.relpath
        record = store.read_json(folder / store.TRIAL_FILE)
        if record is not None:
            if trial.id not in (record.get("id"), store.last_attempt(record).get("id")):
                raise ValueError(f"--reuse: {folder} holds another trial: reuse starts empty folders")
            if state.saved_progress(folder / WORK) is not None:
                began = (store.last_attempt(record).get("reused") or record.get("reused") or {}).get("stage")
                if at is not None and began != at:
                    raise ValueError(
                        f"--reuse-at: {folder} has begun from {began or 'its own start'}, not from {at}'s snapshot: "
                        f"remove that folder to go on from {at}"
                    )
                begun.append(trial)
                continue
        source = reuse / method / f"seed-{trial.seed}" if method else reuse / trial.relpath
        planned.append((trial, plan(trial, source, at)))
    return begun, planned


def reuse_all(
    trials: Sequence[Trial],
    out: Path,
    reuse: Path,
    identity: Callable[[Trial], Mapping[str, Any]],
    write: bool,
    method: str | None = None,
    at: str | None = None,
) -> list[str]:
    """:func:`plans` for ``trials`` (those to run; ``method``, ``at``: as there); with ``write``,
    :func:`apply` each plan. Returns one line per trial.

    :raises ValueError: when ``reuse`` is no folder, a trial's folder holds another trial, or a plan fails.
    """
    begun, planned = plans(trials, out, reuse, method, at)
    lines = [f"reuse: {t.method} seed {t.seed} has begun here and goes on from its own state" for t in begun]
    for trial, reused in planned:
        if write:
            apply(trial, out / trial.relpath, reused, identity(trial))
        lines.append(
            f"reuse: {trial.method} seed {trial.seed} goes on from {reused['store']}'s {reused['stage']} snapshot "
            f"at {reused['step']:,} steps (differs in {', '.join(reused['differs_in']) or 'nothing'})"
        )
    return lines
