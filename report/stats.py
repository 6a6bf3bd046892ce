"""Statistics as pure functions over rliable-style arrays: ``{method: ndarray(runs x tasks)}``.

Here there is one task (T at 0.5 cm), so a score array is ``(seeds, 1)``; curves are ``(seeds, checkpoints)``.
Intervals are rliable's stratified-bootstrap percentile intervals (95 %), with a fixed random state so that
a report rebuilt from the same results shows the same numbers.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.stats
from rliable import library as rly
from rliable import metrics

REPS = 2000
"""Bootstrap replicates."""
CONFIDENCE = 0.95
"""Interval size."""
BOOTSTRAP_SEED = 0
"""Random state of the bootstrap."""


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its interval."""

    value: float
    """Point estimate."""
    low: float
    """Lower end of the 95 % interval."""
    high: float
    """Upper end of the 95 % interval."""


@dataclass(frozen=True)
class Aggregate:
    """Mean and IQM of final success of one method."""

    mean: Estimate
    """Mean over seeds."""
    iqm: Estimate
    """Interquartile mean over seeds (rliable's ``aggregate_iqm``)."""
    runs: int
    """Seeds behind it."""


def _mean_and_iqm(scores: np.ndarray) -> np.ndarray:
    return np.array([metrics.aggregate_mean(scores), metrics.aggregate_iqm(scores)])


def _state() -> np.random.RandomState:
    return np.random.RandomState(BOOTSTRAP_SEED)


def _intervals(
    score_dict: Mapping[str, Any], func: Callable[..., np.ndarray], reps: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's ``get_interval_estimates``; an entry with a single run gets a zero-width interval (every
    bootstrap resample of one run is that run), without resampling."""
    single = {k: v for k, v in score_dict.items() if _runs(v) == 1}
    points: dict[str, np.ndarray] = {}
    intervals: dict[str, np.ndarray] = {}
    for key, value in single.items():
        point = np.asarray(func(*value) if isinstance(value, tuple) else func(value), dtype=float)
        points[key], intervals[key] = point, np.stack([point, point])
    rest = {k: v for k, v in score_dict.items() if k not in single}
    if rest:
        # rliable 1.2's StratifiedBootstrap draws from the global np.random (it ignores random_state):
        # seed it for the call, then put the caller's state back
        saved = np.random.get_state()
        np.random.seed(BOOTSTRAP_SEED)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)  # arch: random_state is deprecated
                p, i = rly.get_interval_estimates(
                    rest, func, reps=reps, confidence_interval_size=CONFIDENCE, random_state=_state()
                )
        finally:
            np.random.set_state(saved)
        points.update(p)
        intervals.update(i)
    return points, intervals


def _runs(value: Any) -> int:
    arrays = value if isinstance(value, tuple) else (value,)
    return max(np.asarray(a).shape[0] for a in arrays)


def aggregates(scores: Mapping[str, np.ndarray], reps: int = REPS) -> dict[str, Aggregate]:
    """Mean and IQM with stratified-bootstrap 95 % intervals, per method.

    :param scores: ``{method: (runs, tasks)}`` final success; a method with no run is left out.
    """
    present = {k: np.asarray(v, dtype=float) for k, v in scores.items() if np.asarray(v).size}
    if not present:
        return {}
    points, intervals = _intervals(present, _mean_and_iqm, reps)
    out = {}
    for method, point in points.items():
        ci = intervals[method]
        out[method] = Aggregate(
            mean=Estimate(float(point[0]), float(ci[0, 0]), float(ci[1, 0])),
            iqm=Estimate(float(point[1]), float(ci[0, 1]), float(ci[1, 1])),
            runs=int(present[method].shape[0]),
        )
    return out


def probability_of_improvement(
    scores: Mapping[str, np.ndarray], reference: str, reps: int = REPS
) -> dict[str, Estimate]:
    """P(reference > other) for every other method (rliable), with stratified-bootstrap intervals."""
    if reference not in scores or not np.asarray(scores[reference]).size:
        return {}
    ref = np.asarray(scores[reference], dtype=float)
    pairs = {
        other: (ref, np.asarray(values, dtype=float))
        for other, values in scores.items()
        if other != reference and np.asarray(values).size
    }
    if not pairs:
        return {}
    points, intervals = _intervals(pairs, metrics.probability_of_improvement, reps)
    return {
        other: Estimate(
            float(np.ravel(points[other])[0]),
            float(np.ravel(intervals[other])[0]),
            float(np.ravel(intervals[other])[1]),
        )
        for other in pairs
    }


def steps_to_threshold(steps: np.ndarray, curves: np.ndarray, threshold: float) -> np.ndarray:
    """Per run, the first checkpoint step at which success reaches ``threshold`` (NaN: never).

    :param steps: ``(checkpoints,)`` environment steps of the columns of ``curves``.
    :param curves: ``(runs, checkpoints)`` success; NaN where a run has no evaluation (shorter run).
    """
    curves = np.atleast_2d(np.asarray(curves, dtype=float))
    steps = np.asarray(steps, dtype=float)
    reached = np.nan_to_num(curves, nan=-np.inf) >= threshold
    first = np.argmax(reached, axis=1)
    return np.where(reached.any(axis=1), steps[first], np.nan)


def median_steps(values: np.ndarray) -> float:
    """Median over runs that reached the threshold; NaN when none did."""
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    return float(np.median(finite)) if finite.size else float("nan")


def curve_estimates(curves: np.ndarray, reps: int = REPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over runs at each checkpoint with its stratified-bootstrap 95 % interval (rliable).

    :param curves: ``(runs, checkpoints)`` success; checkpoints where some run has no value (an
        unfinished run) are NaN in the result.
    :return: ``(iqm, low, high)``, each ``(checkpoints,)``.
    """
    curves = np.atleast_2d(np.asarray(curves, dtype=float))
    iqm = np.full(curves.shape[1], np.nan)
    low, high = iqm.copy(), iqm.copy()
    complete = ~np.isnan(curves).any(axis=0)
    if not complete.any():
        return iqm, low, high
    scores = curves[:, complete][:, None, :]  # runs x tasks (1) x checkpoints

    def per_checkpoint(s: np.ndarray) -> np.ndarray:
        # rliable's aggregate_iqm (scipy's 25 % trimmed mean) of every checkpoint at once
        return np.asarray(scipy.stats.trim_mean(s.reshape(-1, s.shape[-1]), proportiontocut=0.25, axis=0))

    points, intervals = _intervals({"curve": scores}, per_checkpoint, reps)
    iqm[complete], low[complete], high[complete] = points["curve"], intervals["curve"][0], intervals["curve"][1]
    return iqm, low, high
