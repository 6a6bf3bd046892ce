"""A training run's full state on disk, so that a run cut by a time box, a preemption or Ctrl-C resumes.

What a DDPG+HER run needs to go on as if it had not stopped, each piece with the tool made for it: the
networks and optimisers (SB3's ``get_parameters``/``set_parameters``, ``torch.save``), the replay buffer's
filled rows (``numpy.savez``), and the small rest in one pickle: counters, HER's normaliser, the
curriculum's stage and iteration, the checkpoint schedule, SB3's episode statistics and the NumPy and torch
random states. SB3's own ``save``/``load`` is not used: it would pickle the buffer's reward function with
a stale copy of the env (the curriculum would then stop reaching the rewards) and rebuild the normaliser
empty. A resumed run is the run that was never cut, bit for bit (on the same CPU): each sub-env's last
reset is replayed (:class:`ReplayableReset`, the episodes under way at the cycle start where a state is
saved) and the core's per-episode draws are kept. States saved before that was kept resume with fresh
episodes seeded from the saved random state.

Layout of ``STATE`` (written to a sibling folder first, then renamed, so a kill while saving keeps the
previous state): ``params.pt``, ``buffer.npz``, ``progress.pkl``.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from methods.network import FixedMeanStd

STATE = "state"
"""Folder of the saved state inside a run's work folder."""

BUFFER_ARRAYS = ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length")
"""The HER buffer's per-row arrays besides its observation dicts (SB3 ``HerReplayBuffer``)."""


ResetRecord = tuple[int | None, Mapping[str, Any], Mapping[str, Any]]
"""What a reset drew from: its seed, the env's random state before it, and :attr:`ReplayableReset.SETTINGS`."""


class ReplayableReset(gym.Wrapper):
    """The outermost wrapper of a training env: keeps what its last reset drew from (``reset_record``: the seed
    it was given, the env's random state before it and the settings of :attr:`SETTINGS`), so that a resumed run
    draws the episodes under way again (:meth:`replay`: the next reset takes them instead of what it is given).
    Every random draw of a reset, the layout's and the reset levers', comes from the env's own ``np_random``,
    and the two-cube env resets MuJoCo's data whole (``mj_resetData``), so the same record gives the same
    episode start. That makes a resume exact where every sub-env starts an episode at each cycle start, where
    states are saved: the two-cube tasks and Fetch's own, whose episodes never end before their time limit.
    Written by hand: gymnasium pickles an env as its constructor's arguments, not its state."""

    SETTINGS = ("air_cap",)
    """The env's settings that a reset reads and that change between a reset and the next cycle start, where a
    resumed run sets them anew (``AirRamp``'s cap): recorded, and set again for the replayed reset."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.reset_record: ResetRecord | None = None
        """The last reset's :data:`ResetRecord` (``None`` before the first reset)."""
        self._replay: ResetRecord | None = None

    def replay(self, record: ResetRecord) -> None:
        """Make the next reset the one ``record`` describes (a saved state's ``reset_record``)."""
        self._replay = record

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        base = self.env.unwrapped
        if self._replay is not None:
            seed, before, settings = self._replay
            self._replay = None
            base.np_random.bit_generator.state = before
            for name, value in settings.items():
                setattr(base, name, value)
        settings = {name: getattr(base, name) for name in self.SETTINGS if hasattr(base, name)}
        self.reset_record = (seed, base.np_random.bit_generator.state, settings)
        return self.env.reset(seed=seed, options=options)


def state_dir(workdir: str | Path) -> Path:
    """Where a run keeps its state inside ``workdir``."""
    return Path(workdir) / STATE


def _siblings(workdir: str | Path) -> tuple[Path, Path, Path]:
    final = state_dir(workdir)
    return final, final.with_name(final.name + ".new"), final.with_name(final.name + ".old")


def _saved(workdir: str | Path) -> Path | None:
    """The complete saved state: ``state/``, or ``state.old/`` when a kill hit :func:`save` between its
    two renames (``state.new/`` may be incomplete and is never read)."""
    final, _, old = _siblings(workdir)
    for path in (final, old):
        if (path / "progress.pkl").exists():
            return path
    return None


def saved_progress(workdir: str | Path) -> dict[str, Any] | None:
    """``{"step": ..., "elapsed_s": ...}`` of the state saved in ``workdir``, or ``None`` if there is none."""
    path = _saved(workdir)
    if path is None:
        return None
    with (path / "progress.pkl").open("rb") as f:
        progress = pickle.load(f)
    return {"step": int(progress["num_timesteps"]), "elapsed_s": float(progress["elapsed_s"])}


def saved_normalizer(source: str | Path) -> tuple[int, Any]:
    """The step and the normaliser (``methods.network.GoalNormalizer``) of the state saved in ``source``
    (a ``state/`` folder or the folder holding one), for probes of what a run's networks were fed.

    :raises FileNotFoundError: when ``source`` holds no saved state.
    """
    _, progress = _source(source)
    return int(progress["num_timesteps"]), progress["normalizer"]


def save(model: Any, callback: Any, workdir: str | Path, elapsed_s: float) -> Path:
    """Write the state of ``model`` (a :class:`~methods.core.HerDDPG`) and of its callbacks (a
    :class:`methods.callbacks.TrainingCallbacks`: each callback's ``STATE``, and the curriculum's)."""
    final, tmp, old = _siblings(workdir)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    th.save(model.get_parameters(), tmp / "params.pt")
    buf = model.replay_buffer
    rows = buf.buffer_size if buf.full else buf.pos
    arrays = {f"obs.{k}": v[:rows] for k, v in buf.observations.items()}
    arrays |= {f"next_obs.{k}": v[:rows] for k, v in buf.next_observations.items()}
    arrays |= {name: getattr(buf, name)[:rows] for name in BUFFER_ARRAYS}
    np.savez(tmp / "buffer.npz", current_ep_start=buf._current_ep_start, **arrays)  # that one is per env
    cur = callback.curriculum
    progress = {
        "num_timesteps": model.num_timesteps,
        "elapsed_s": elapsed_s,
        "n_updates": model._n_updates,
        "episode_num": model._episode_num,
        "norm_pos": model._norm_pos,
        "normalizer": model.normalizer,
        "last_train_stats": model.last_train_stats,
        "stages": None if cur is None else cur.stages,
        "buffer": {"pos": buf.pos, "full": buf.full, "rows": rows},
        "ep_info_buffer": model.ep_info_buffer,
        "ep_success_buffer": model.ep_success_buffer,
        "curriculum": None
        if cur is None
        else {k: getattr(cur, k) for k in ("k", "cycle", "stage_start", "converged", "rung", "recent")},
        "callbacks": callback.state(),
        "episodes": _episodes(model),
        "episode_draws": {
            "hold": model._hold_episodes,
            "greedy": model._greedy_episodes,
            "relay": model._relay_episodes,
        },
        "numpy_rng": np.random.get_state(),
        "torch_rng": th.get_rng_state(),
        "lineage": model.lineage,
    }
    with (tmp / "progress.pkl").open("wb") as f:
        pickle.dump(progress, f)
        f.flush()
        os.fsync(f.fileno())
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def _one_callback(saved: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A state saved before the callbacks were split (one ``TrainingCallback``) as the split callbacks' parts."""
    return {
        "checkpoints": {k: saved[k] for k in ("next_eval", "last_eval_step", "history")},
        "diagnostics": {"moved_cube2": saved["moved_cube2"]},
    }


SNAPSHOTS = "stages"
"""Folder, inside a run's work folder, of the states kept at the end of each stage (``stage_snapshots``)."""
AT_FINAL_DELTA = "-final_delta"
"""Suffix of the last stage's snapshot at the cycle its delta first reaches the last value (``stage_snapshots``):
``<workdir>/stages/T-final_delta/state``."""


def snapshot(model: Any, callback: Any, workdir: str | Path, stage: str, elapsed_s: float) -> Path:
    """Keep the state at the end of ``stage`` in ``<workdir>/stages/<stage>/state``, beside the run's own."""
    return save(model, callback, Path(workdir) / SNAPSHOTS / stage, elapsed_s)


def load(model: Any, callback: Any, workdir: str | Path) -> float:
    """Restore a state written by :func:`save` into a freshly built ``model`` and ``callback`` of the same
    settings; returns the wall seconds the run had trained before. Sets the envs' task and delta."""
    path = _saved(workdir)
    if path is None:
        raise FileNotFoundError(f"no saved training state in {workdir}")
    with (path / "progress.pkl").open("rb") as f:
        progress = pickle.load(f)
    cur = callback.curriculum
    if (cur is None) != (progress["curriculum"] is None):
        raise ValueError("the saved state and this run disagree on whether there is a curriculum")
    if cur is not None and progress["stages"] != cur.stages:
        raise ValueError(
            f"the curriculum's stages differ from the saved run's ({progress['stages']} != {cur.stages}): "
            "resume with the same budget"
        )
    fixed = isinstance(model.normalizer.goal, FixedMeanStd)
    if fixed != isinstance(progress["normalizer"].goal, FixedMeanStd):
        raise ValueError(
            f"the saved state's goal statistics are {'running' if fixed else 'fixed'}, this run's "
            f"{'fixed' if fixed else 'running'} (goal_norm): resume with the same settings"
        )
    _load_learner(model, path, progress)
    model.num_timesteps = progress["num_timesteps"]
    model._n_updates = progress["n_updates"]
    model._episode_num = progress["episode_num"]
    model.last_train_stats = progress["last_train_stats"]
    model.ep_info_buffer = progress["ep_info_buffer"]
    model.ep_success_buffer = progress["ep_success_buffer"]
    model.lineage = progress.get("lineage", [])  # states saved before lineage was kept have none
    if cur is not None:
        for key, value in progress["curriculum"].items():
            setattr(cur, key, value)
        model.env.env_method("set_task", cur.stage.task)
        model.env.env_method("set_difficulty", cur.delta)
    callback.load_state(progress["callbacks"] if "callbacks" in progress else _one_callback(progress["callback"]))
    np.random.set_state(progress["numpy_rng"])
    th.set_rng_state(progress["torch_rng"])
    episodes = progress.get("episodes")
    if episodes is not None and len(episodes) == model.env.num_envs:
        for i, record in enumerate(episodes):  # SB3's first reset of the run (its learn) draws them again
            model.env.env_method("replay", record, indices=[i])
        draws = progress["episode_draws"]  # only where this run makes them, as the saved run did
        model._hold_episodes = draws["hold"] if model.keep_hold is not None else None
        model._greedy_episodes = draws["greedy"] if model.greedy_share > 0 else None
        model._relay_episodes = draws.get("relay") if model.relay is not None else None
    else:  # a state saved before the episodes were kept: fresh ones, the same for the same state
        model.env.seed(int(np.random.randint(0, 2**31 - 1)))
    return float(progress["elapsed_s"])


def _episodes(model: Any) -> list[Any] | None:
    """Each training sub-env's last reset (:class:`ReplayableReset`), or ``None`` where an env has no record."""
    records = model.env.get_attr("reset_record") if model.env.has_attr("reset_record") else None
    return None if records is None or any(r is None for r in records) else list(records)


def warm_start(model: Any, source: str | Path) -> None:
    """Start a freshly built ``model`` from the networks, optimisers, normaliser and replay buffer of the
    state saved in ``source`` (a ``state/`` folder or the folder holding one); its counters, curriculum,
    checkpoint schedule and random state stay the new run's, and so do goal statistics it fixed itself
    (``goal_norm = "workspace"``: a switch from running ones). Rewards of the loaded transitions are
    recomputed for the new run's task and delta when sampled, as for its own.

    :raises FileNotFoundError: when ``source`` holds no saved state.
    :raises ValueError: when the state does not fit the model (other networks, spaces or buffer size), or
        its goal statistics are fixed and the model's running.
    """
    path, progress = _source(source)
    own_goal = model.normalizer.goal
    fixed = isinstance(own_goal, FixedMeanStd)
    if not fixed and isinstance(progress["normalizer"].goal, FixedMeanStd):
        raise ValueError(f"the state in {path} has fixed goal statistics: this run's must be fixed too (goal_norm)")
    try:
        _load_learner(model, path, progress, widen=True)
    except (RuntimeError, ValueError, KeyError) as error:
        raise ValueError(f"the state in {path} does not fit this run: {error}") from error
    if fixed:  # the run's own fixed goal statistics (goal_norm) win over the loaded ones
        model.normalizer.goal = own_goal
        model.normalizer.apply(model.policy)
    for optimizer, lr in ((model.actor.optimizer, model.actor_lr), (model.critic.optimizer, model.critic_lr)):
        for group in optimizer.param_groups:  # the loaded optimiser state brought the source run's rates
            group["lr"] = lr
    model.lineage = _lineage(path, progress)


def keep_delta(curriculum: Any, source: str | Path) -> None:
    """Give ``curriculum`` (a fresh run's, with a success rule) the rung of delta the state saved in ``source``
    stood at, in the same stage (``init_keeps_delta``).

    :raises ValueError: when the state has no curriculum, or stood in another stage than the run's first.
    """
    path, progress = _source(source)
    saved = progress["curriculum"]
    if saved is None:
        raise ValueError(f"the state in {path} has no curriculum to take delta from (init_keeps_delta)")
    task = progress["stages"][saved["k"]].task
    if task != curriculum.stage.task:
        raise ValueError(
            f"the state in {path} stood in stage {task}, this run starts in {curriculum.stage.task}: "
            "init_keeps_delta goes on in the same stage only"
        )
    curriculum.rung = int(saved["rung"])


def load_policy(model: Any, source: str | Path) -> int:
    """Give a freshly built ``model`` the networks and normaliser of the state saved in ``source`` (a
    ``state/`` folder or the folder holding one), for probes of a stage's policy: no replay buffer or
    optimiser state is read. Returns the state's step.

    :raises FileNotFoundError: when ``source`` holds no saved state.
    :raises ValueError: when the state's networks do not fit the model's.
    """
    path, progress = _source(source)
    params = th.load(path / "params.pt", weights_only=False)
    try:  # strict: a key missing or left over would keep a fresh network beside the saved normaliser
        model.policy.load_state_dict(params["policy"], strict=True)
    except (RuntimeError, KeyError) as error:
        raise ValueError(f"the state in {path} does not fit this model: {error}") from error
    model.normalizer = progress["normalizer"]
    model.normalizer.apply(model.policy)
    return int(progress["num_timesteps"])


def _source(source: str | Path) -> tuple[Path, dict[str, Any]]:
    """The saved state in ``source`` (a ``state/`` folder or the folder holding one) and its progress."""
    path = Path(source) if (Path(source) / "progress.pkl").exists() else _saved(source)
    if path is None:
        raise FileNotFoundError(f"no saved training state in {source} to start from")
    with (path / "progress.pkl").open("rb") as f:
        return path, pickle.load(f)


def lineage(source: str | Path) -> list[dict[str, Any]]:
    """The saved states a warm start from ``source`` descends from, oldest first, ending with ``source``'s
    own: each one's path, step and, where its run folder still holds a ``run.json``, that run's command and
    commit. A run started from it keeps the list in its own state, so a chain of warm starts (A1 -> A2 ->
    a variant of A2) stays traceable from its last run.

    :raises FileNotFoundError: when ``source`` holds no saved state.
    """
    return _lineage(*_source(source))


RECORDS = (("run.json", "."), ("trial.json", ".."))
"""Where the run that saved a state recorded its command and commit, relative to its workdir: an old
``tatd train --out`` folder's ``run.json`` in the workdir itself, or the runner's ``trial.json`` one level
up (a trial's workdir is ``METHOD/seed-S/work``). Read as plain JSON: this package imports no runner."""


def _lineage(path: Path, progress: dict[str, Any]) -> list[dict[str, Any]]:
    path = path.resolve()
    entry: dict[str, Any] = {"state": str(path), "step": int(progress["num_timesteps"])}
    workdir = path.parent  # beside the run's own state, <workdir>/state
    if path.parent.parent.name == SNAPSHOTS:  # a stage's snapshot, <workdir>/stages/<name>/state
        workdir = path.parents[2]
    for name, where in RECORDS:
        record = workdir / where / name
        if record.exists():
            with contextlib.suppress(ValueError, OSError):
                meta = json.loads(record.read_text())
                commit = meta.get("commit", meta.get("git_commit"))
                entry |= {k: meta[k] for k in ("command",) if k in meta} | ({"commit": commit} if commit else {})
            break
    return [*progress.get("lineage", []), entry]


def _load_learner(model: Any, path: Path, progress: dict[str, Any], widen: bool = False) -> None:
    """What a resume and a warm start both restore: networks and optimisers, buffer rows, normaliser.
    ``widen`` (a warm start): a model with more critics than the state keeps its added ones as built."""
    params = th.load(path / "params.pt", weights_only=False)
    model.set_parameters(_with_added_critics(model, params) if widen else params, exact_match=True, device="cpu")
    _load_buffer(model.replay_buffer, path / "buffer.npz", progress["buffer"])
    model._norm_pos = progress["norm_pos"]
    model.normalizer = progress["normalizer"]
    model.normalizer.apply(model.policy)


def _with_added_critics(model: Any, params: dict[str, Any]) -> dict[str, Any]:
    """``params`` of a one-critic state for a ``model`` with more critics (``twin_critics``): the saved critic
    becomes the first, each added critic and its target keep the model's fresh initialisation, and the
    critic optimiser keeps the saved moments of the first critic's parameters (the added ones start without
    any). ``params`` unchanged when the critics already match, so a misfit is still reported by the load."""
    own = model.policy.state_dict()
    saved = params.get("policy", {})
    added = [k for k in own if k not in saved and k.startswith(("critic.qf", "critic_target.qf"))]
    if not added or any(k not in own for k in saved):
        return params
    fresh = model.critic.optimizer.state_dict()["param_groups"]
    optimizer = params["critic.optimizer"]
    added_params = sum(1 for net in model.critic.q_networks[1:] for _ in net.parameters())
    saved_sizes = [len(g["params"]) for g in optimizer["param_groups"]]
    if saved_sizes != [len(f["params"]) - added_params for f in fresh]:
        raise ValueError(f"the saved critic optimiser holds {saved_sizes} parameters per group, not one critic's")
    # the critic's parameters are qf0's then the added ones'; saved moments are indexed by position
    groups = [{**g, "params": f["params"]} for g, f in zip(optimizer["param_groups"], fresh, strict=True)]
    return {
        **params,
        "policy": {**saved, **{k: own[k] for k in added}},
        "critic.optimizer": {**optimizer, "param_groups": groups},
    }


def _load_buffer(buf: Any, path: Path, meta: dict[str, Any]) -> None:
    rows = meta["rows"]
    if rows > buf.buffer_size:
        raise ValueError(f"saved buffer has {rows} rows, more than this run's buffer_size {buf.buffer_size}")
    if meta["full"] and rows != buf.buffer_size:  # its wrapped episodes index modulo the saved size
        raise ValueError(f"saved buffer is full at {rows} rows: this run's buffer_size must be the same")
    with np.load(path) as data:
        if data["current_ep_start"].shape != buf._current_ep_start.shape:
            raise ValueError(f"saved buffer has {data['current_ep_start'].shape[0]} envs, this run {buf.n_envs}")
        for store, prefix in ((buf.observations, "obs."), (buf.next_observations, "next_obs.")):
            for key in store:
                store[key][:rows] = data[prefix + key]
        for name in BUFFER_ARRAYS:
            getattr(buf, name)[:rows] = data[name]
        buf._current_ep_start[:] = data["current_ep_start"]
    buf.pos, buf.full = meta["pos"], meta["full"]
    buf._valid = None


class StopRequest:
    """Set by SIGTERM or SIGINT while :func:`stop_on_signals` is active; training checks it at cycle starts."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __bool__(self) -> bool:
        return self.signal is not None


@contextlib.contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """Turn the first SIGTERM or SIGINT into a :class:`StopRequest` (a second one acts as usual), so the run
    can stop at a cycle boundary and save itself. Outside the main thread nothing is installed."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous: dict[signal.Signals, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        request.signal = signum
        for sig, before in previous.items():  # the next signal is handled as before
            signal.signal(sig, before)
        os.write(2, f"signal {signum}: stopping at the next cycle to save the run's state\n".encode())  # no print:
        # a handler that prints while the interrupted code prints would raise "reentrant call"

    for sig in (signal.SIGTERM, signal.SIGINT):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield request
    finally:
        for sig, before in previous.items():
            signal.signal(sig, before)


def clock(offset_s: float = 0.0) -> Callable[[], float]:
    """Seconds since now, plus ``offset_s`` (what an earlier part of the run took)."""
    start = time.time() - offset_s
    return lambda: time.time() - start


def remove(workdir: str | Path) -> None:
    """Delete the saved state in ``workdir`` and any leftover of an interrupted save."""
    for path in _siblings(workdir):
        shutil.rmtree(path, ignore_errors=True)
