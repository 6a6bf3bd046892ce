"""The report's figures, as matplotlib ``Figure`` objects built from tidy tables and statistics."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from report.load import curves
from report.stats import REPS, Aggregate, curve_estimates

LABELS = {
    "tatd_her": "TATD-HER",
    "reward_shaping": "Reward shaping",
    "overcoming": "Overcoming",
    "her": "HER",
    "ddpg": "DDPG",
    "ppo": "PPO",
    "tatd_her_no_tatd": "TATD-HER w/o TATD",
    "tatd_her_no_her": "TATD-HER w/o HER",
    "tatd_her_no_ta": "TATD-HER w/o TA",
    "tatd_her_no_td": "TATD-HER w/o TD",
}
"""How the figures name the methods (the paper's names)."""

STAGE_COLOURS = {"A1": "#fde0c5", "A2": "#c6dbef", "T": "#c7e9c0"}


def _subplots(*grid: int, figsize: tuple[float, float], layout: Any = None, **kwargs: Any) -> tuple[Figure, Any]:
    """``plt.subplots`` without pyplot: a figure nothing keeps a reference to, so none is left open."""
    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(*grid, **kwargs)


def label(method: str) -> str:
    """Display name of a method."""
    return LABELS.get(method, method)


def colours(methods: Sequence[str]) -> dict[str, tuple[float, ...]]:
    """One stable colour per method (tab10 in figure order)."""
    cmap = matplotlib.colormaps["tab10"]
    return {m: tuple(cmap(i % 10)) for i, m in enumerate(methods)}


def bar_chart(methods: Sequence[str], scores: Mapping[str, np.ndarray], aggregates: Mapping[str, Aggregate]) -> Figure:
    """Fig. 1(d): mean final success per method with its 95 % interval and one dot per seed."""
    fig, ax = _subplots(figsize=(max(6.0, 0.8 * len(methods) + 2), 4.0), layout="constrained")
    palette = colours(methods)
    rng = np.random.default_rng(0)
    for i, method in enumerate(methods):
        values = np.asarray(scores.get(method, np.zeros((0, 1)))).ravel()
        agg = aggregates.get(method)
        if agg is not None:
            mean = agg.mean
            ax.bar(i, 100 * mean.value, color=palette[method], alpha=0.75, width=0.7)
            ax.errorbar(
                i,
                100 * mean.value,
                yerr=[[100 * (mean.value - mean.low)], [100 * (mean.high - mean.value)]],
                color="black",
                capsize=4,
                lw=1.2,
            )
            ax.text(i, 100 * mean.high + 2, f"{100 * mean.value:.0f}%", ha="center", fontsize=8)
        else:
            ax.text(i, 2, "no finished\ntrial", ha="center", fontsize=7, color="grey")
        if values.size:
            jitter = rng.uniform(-0.15, 0.15, values.size)
            ax.scatter(i + jitter, 100 * values, s=14, color="black", zorder=3, label="seed" if i == 0 else None)
    ax.set_xticks(range(len(methods)), [label(m) for m in methods], rotation=30, ha="right")
    ax.set_xlim(-0.6, len(methods) - 0.4)  # one slot per method, a lone one centred
    ax.set_ylim(0, 108)
    ax.set_ylabel("success rate of the final policy (%)")
    ax.set_title("Final success on T at 0.5 cm\n(mean, 95% bootstrap CI, dots: seeds)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return fig


DIAGNOSTIC_5CM = "success_5cm"
"""The evaluation's 5 cm diagnostic of goal tasks: the final goal distance under 5 cm, every cube within 5 cm of
its target on the two-cube tasks (never a score)."""


def success_curves(methods: Sequence[str], evals: pd.DataFrame, reps: int = REPS, column: str = "success") -> Figure:
    """Success at 0.5 cm on T (or, with ``column = DIAGNOSTIC_5CM``, the 5 cm diagnostic) against
    environment steps: IQM over seeds with its 95 % band."""
    fig, ax = _subplots(figsize=(8.0, 4.5), layout="constrained")
    palette = colours(methods)
    for method in methods:
        steps, runs = curves(evals, method, column)
        if not steps.size:
            continue
        iqm, low, high = curve_estimates(runs, reps)
        ax.plot(steps, 100 * iqm, color=palette[method], label=f"{label(method)} ({runs.shape[0]})", lw=1.6)
        ax.fill_between(steps, 100 * low, 100 * high, color=palette[method], alpha=0.2, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    if column == "success":
        ax.set_title("Success on T at 0.5 cm during training (IQM over seeds, 95% CI band)")
    else:
        ax.set_title("Goals met within 5 cm (a diagnostic, not a score): IQM, 95% CI band")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, title="method (seeds)", title_fontsize=7)
    return fig


def curriculum_timeline(evals: pd.DataFrame, method: str = "tatd_her") -> Figure:
    """The curriculum of ``method``: stage (shaded) and delta over steps, with success on the stage."""
    fig, (top, bottom) = _subplots(2, 1, figsize=(8.0, 4.8), sharex=True, layout="constrained")
    rows = evals[evals["method"] == method].sort_values(["seed", "step"])
    if rows.empty:
        top.text(0.5, 0.5, f"no evaluation of {label(method)}", ha="center", transform=top.transAxes)
        return fig
    first = rows[rows["seed"] == rows["seed"].min()]
    steps = first["step"].to_numpy(dtype=float)
    edges = np.concatenate([[0.0], steps])
    for (lo, hi), stage in zip(itertools.pairwise(edges), first["stage"], strict=True):
        for ax in (top, bottom):
            ax.axvspan(lo, hi, color=STAGE_COLOURS.get(str(stage), "#eeeeee"), lw=0)
    for stage, colour in STAGE_COLOURS.items():
        top.fill_between([], [], color=colour, label=f"stage {stage}")
    for seed, group in rows.groupby("seed"):
        top.step(group["step"], 100 * group["delta"], where="pre", lw=1.3, label=f"δ, seed {seed}")
        bottom.plot(group["step"], 100 * group["success_stage"], lw=1.3, marker=".", label=f"seed {seed}")
    top.set_ylabel("δ (cm)")
    top.set_title(f"{label(method)} curriculum: stage (shaded, seed {int(first['seed'].iloc[0])}) and δ")
    top.legend(fontsize=7, ncol=3)
    bottom.set_ylabel("success on stage (%)")
    bottom.set_xlabel("environment steps")
    bottom.set_ylim(-2, 102)
    return fig


def filmstrip(frames: Sequence[np.ndarray], title: str, steps: Sequence[int] = ()) -> Figure:
    """Frames side by side (like the paper's Fig. 1(b)), titled with their episode step."""
    n = max(1, len(frames))
    fig, axes = _subplots(1, n, figsize=(2.2 * n, 2.6), layout="constrained", squeeze=False)
    for i, ax in enumerate(axes[0]):
        if i < len(frames):
            ax.imshow(frames[i])
            ax.set_title(f"step {steps[i]}" if i < len(steps) else f"frame {i + 1}", fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    return fig
