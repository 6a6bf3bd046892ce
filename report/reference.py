"""Committed reference curves (``results/reference/``): small CSVs cut from ``tatd train --out`` runs, and
the figure of them shown in results/README.md, so anyone can compare their machine's curves with ours.

    python -m report.reference NAME RUN_DIR [RUN_DIR ...]   # writes results/reference/NAME.csv (+ .json)
    python -m report.reference --figure                      # results/reference/reference.png from all CSVs
    python -m report.reference --milestones NAME             # steps and minutes to 0.5 and 0.9, per run and stage
    python -m report.reference --episodes ENV RUN_DIR        # the run's policy on its evaluation episodes, one row each
    python -m report.reference --probe RUN_DIR [...]         # two-cube policies on A1 goals, A2 goals, placed starts
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

if TYPE_CHECKING:
    from methods.base import Policy

REFERENCE = Path("results/reference")
COLUMNS = [
    "run",
    "step",
    "minutes",
    "success",
    "success_stage",
    "delta",
    "stage",
    "seed",
    "train_success",
    "success_5cm",
    "final_distance",
    "success_5cm_stage",
    "final_distance_stage",
    "dist_cube1",
    "dist_cube2",
    "moved_cube2",
    "dist_cube1_stage",
    "dist_cube2_stage",
    "moved_cube2_stage",
    "train_moved_cube2",
]


def collect(name: str, runs: list[Path], out: Path = REFERENCE) -> Path:
    """Concatenate the runs' ``evals.csv`` (the reference columns only) into ``out/NAME.csv`` and record
    each run's command, commit and machine (from its ``run.json``) in ``out/NAME.json``, with the step and
    commit of each resume and, for a warm-started run, the chain of states it started from."""
    frames, meta = [], []
    for run in runs:
        df = pd.read_csv(run / "evals.csv").assign(run=run.name)
        frames.append(df[[c for c in COLUMNS if c in df.columns]])
        info = json.loads((run / "run.json").read_text())
        entry = {"run": run.name} | {
            k: info.get(k) for k in ("command", "commit", "machine", "method", "task", "seed", "steps")
        }
        if info.get("resumes"):
            entry["resumes"] = [{k: r.get(k) for k in ("at_step", "commit")} for r in info["resumes"]]
        if info.get("warm_start"):
            entry["warm_start"] = info["warm_start"]
        meta.append(entry)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.csv"
    pd.concat(frames).to_csv(path, index=False, float_format="%.4g")
    (out / f"{name}.json").write_text(json.dumps(meta, indent=2) + "\n")
    return path


def milestones(df: pd.DataFrame, thresholds: tuple[float, ...] = (0.5, 0.9)) -> pd.DataFrame:
    """One row per run and stage: the stage's first evaluation, the first evaluation at which success reached
    each threshold (steps, minutes), on the stage itself (``success_stage``) where a curriculum recorded it,
    else on the evaluated task (``success``); the last evaluation closes the row. Empty cells: not reached."""
    rows = []
    for (run, stage), part in df.groupby(["run", "stage"], sort=False, dropna=False):
        metric = "success_stage" if "success_stage" in part and part["success_stage"].notna().all() else "success"
        last = part.iloc[-1]
        row: dict[str, object] = {"run": run, "stage": stage, "metric": metric, "first_eval": int(part["step"].iloc[0])}
        for thr in thresholds:
            hit = part[part[metric] >= thr]
            row[f"step_{thr:g}"] = int(hit["step"].iloc[0]) if len(hit) else None
            row[f"minutes_{thr:g}"] = float(hit["minutes"].iloc[0]) if len(hit) else None
        row.update(last_step=int(last["step"]), last_minutes=float(last["minutes"]), last_success=float(last[metric]))
        rows.append(row)
    out = pd.DataFrame(rows)
    steps = [f"step_{thr:g}" for thr in thresholds]
    out[steps] = out[steps].astype("Int64")
    return out


def figure(folder: Path = REFERENCE) -> Path:
    """One panel per reference CSV: success at the nominal threshold against wall minutes, one line per run;
    on two-cube runs (a ``delta`` column) a dotted twin shows the 5 cm diagnostic where it was recorded, and
    on curriculum runs a dashed twin the success on the current stage, with a grey line at each switch.
    A run warm-started from another's state is marked ``*``: its minutes and steps count from its own start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    csvs = sorted(folder.glob("*.csv"))
    ncols = min(3, len(csvs))
    nrows = -(-len(csvs) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.4 * nrows), squeeze=False)
    for ax in axes.flat[len(csvs) :]:
        ax.set_visible(False)
    for ax, csv in zip(axes.flat, csvs, strict=False):
        df = pd.read_csv(csv)
        two_cube = "delta" in df and df["delta"].notna().any()
        twins: set[str] = set()  # the dotted and dashed twins take their run's colour, named once per panel
        warm = warm_started(csv.with_suffix(".json"))
        for run, rows in df.groupby("run"):
            label = f"{run} *" if run in warm else str(run)
            (line,) = ax.plot(rows["minutes"], rows["success"], marker=".", label=label)
            if two_cube and "success_5cm" in rows and rows["success_5cm"].notna().any():
                ax.plot(rows["minutes"], rows["success_5cm"], ls=":", color=line.get_color())
                twins.add(":")
            if "stage" in rows and rows["stage"].nunique() > 1:  # a curriculum: success on its current stage
                ax.plot(rows["minutes"], rows["success_stage"], ls="--", color=line.get_color())
                twins.add("--")
                for _, first in rows.drop_duplicates("stage").iloc[1:].iterrows():
                    ax.axvline(first["minutes"], color="grey", lw=0.6)
                    ax.text(first["minutes"], 0.5, f" {first['stage']}", fontsize=7, color="grey")
        ax.axhline(0.9, color="grey", lw=0.8, ls="--")
        xlabel = "wall minutes (2-core machine)" + ("; * from a warm start" if warm & set(df["run"]) else "")
        ax.set(title=csv.stem, xlabel=xlabel, ylabel="eval success", ylim=(-0.03, 1.03))
        for ls, what in ((":", "dotted: within 5 cm"), ("--", "dashed: on the stage")):
            if ls in twins:
                ax.plot([], [], ls=ls, color="grey", label=what)
        ax.legend(fontsize=6 if df["run"].nunique() > 6 else 7, ncol=2 if df["run"].nunique() > 6 else 1)
    fig.tight_layout()
    path = folder / "reference.png"
    fig.savefig(path, dpi=110)
    return path


def warm_started(meta: Path) -> set[str]:
    """The runs of a reference ``.json`` that started from another run's saved state (``init_from``)."""
    entries = json.loads(meta.read_text()) if meta.exists() else []
    return {e.get("run", "") for e in entries if e.get("warm_start") or "init_from=" in str(e.get("command", ""))}


def episodes(env_id: str, policy_file: Path, n: int = 50, seed: int | None = None) -> pd.DataFrame:
    """One row per evaluation episode of a saved policy on a gymnasium-robotics Fetch task, on the episodes
    ``tatd train`` scores: success at the last step, the goal's height above the object's start and its
    distance on the table, the final distance, and how far the object moved. Tells which goals fail."""
    import numpy as np

    from envs.seeds import REFERENCE_EVAL as EVAL_SEED
    from methods.policy import SB3Policy
    from protocols.evaluation import Evaluator

    evaluator = Evaluator(env_id)
    try:
        records = evaluator.episodes(SB3Policy.load(policy_file), n, EVAL_SEED if seed is None else seed)
    finally:
        evaluator.close()
    rows = []
    for i, e in enumerate(records):
        start, goal, end = e.first_obs["achieved_goal"], e.first_obs["desired_goal"], e.last_obs["achieved_goal"]
        rows.append(
            {
                "episode": i,
                "success": bool(e.success),
                "goal_height": float(goal[2] - start[2]),
                "goal_xy": float(np.linalg.norm(goal[:2] - start[:2])),
                "final_distance": float(np.linalg.norm(end - goal)),
                "moved": float(np.linalg.norm(end - start)),
            }
        )
    return pd.DataFrame(rows)


PROBES = (("A1 goals", "A1", 0.0), ("A2 goals", "A2", 0.0), ("A2, cube 1 placed", "A2", 1.0))
"""The probe's conditions: (name, task, placed_start). The A1 and A2 episodes share cube layouts and cube 1's
target (a seed draws one layout for every task); only cube 2's target differs: its start in A1."""

HELD = 0.03
"""Cube 1 counts as held at the end when it is within 3 cm of the grip point with the fingers closed on it."""


def probe(policy: Policy, n: int = 50, seed: int | None = None) -> pd.DataFrame:
    """A two-cube policy on the same episodes under :data:`PROBES`, through the evaluation routine, one row
    each: success at 0.5 cm, cube 1 on its target (< 0.5 cm) and held at the last step, cube 2's median final
    distance and share moved. Tells whether a policy that leaves cube 1 off its target on A2 goals has lost
    the skill (it fails on A1 goals too) or withholds it when cube 2 has to move. A diagnostic, never a score."""
    from functools import partial

    import numpy as np

    from envs import NOMINAL_DELTA, make_env
    from envs.seeds import REFERENCE_EVAL as EVAL_SEED
    from envs.two_cube import MOVED, OBS_CUBE1_REL_POS, OBS_GRIPPER_STATE
    from protocols.evaluation import Evaluator

    rows = []
    for name, task, placed in PROBES:
        evaluator = Evaluator(task, factory=partial(make_env, placed_start=placed))
        try:
            records = evaluator.episodes(policy, n, EVAL_SEED if seed is None else seed)
        finally:
            evaluator.close()
        obs = np.stack([e.last_obs["observation"] for e in records])
        width = obs[:, OBS_GRIPPER_STATE].sum(axis=1)  # ~5 cm when closed on a 5 cm cube, ~10 cm open
        held = (np.linalg.norm(obs[:, OBS_CUBE1_REL_POS], axis=1) < HELD) & (width > 0.02) & (width < 0.06)
        info = [e.last_info for e in records]
        rows.append(
            {
                "probe": name,
                "success": float(np.mean([e.success for e in records])),
                "cube1_placed": float(np.mean([i["dist_cube1"] < NOMINAL_DELTA for i in info])),
                "cube1_held": float(held.mean()),
                "dist_cube2": float(np.median([i["dist_cube2"] for i in info])),
                "moved_cube2": float(np.mean([i["moved_cube2"] > MOVED for i in info])),
            }
        )
    return pd.DataFrame(rows)


def print_probe(runs: list[Path]) -> int:
    from methods.policy import SB3Policy

    for run in runs:
        print(f"{run.name}:\n{probe(SB3Policy.load(run / 'policy.pt')).round(3).to_string(index=False)}")
    return 0


def print_episodes(env_id: str, policy_file: Path) -> int:
    table = episodes(env_id, policy_file)
    print(table.round(3).to_string(index=False))
    failed = sorted(table.goal_height[~table.success].round(3))
    print(f"success {table.success.mean():.2f}; goal heights of the failed episodes (m): {failed}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m report.reference")
    parser.add_argument("name", nargs="?")
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--figure", action="store_true")
    parser.add_argument("--milestones", action="store_true", help="print NAME's milestones instead of collecting")
    parser.add_argument("--episodes", action="store_true", help="NAME is a Fetch env id, RUNS one run folder")
    parser.add_argument("--probe", action="store_true", help="NAME and RUNS are two-cube run folders with policy.pt")
    args = parser.parse_args(argv)
    if args.probe:
        runs = [Path(args.name), *args.runs] if args.name else []
        if not runs or not all((r / "policy.pt").is_file() for r in runs):
            parser.error("--probe needs two-cube run folders holding policy.pt")
        return print_probe(runs)
    if args.episodes:
        if not args.name or len(args.runs) != 1 or not (args.runs[0] / "policy.pt").is_file():
            parser.error("--episodes needs ENV and one run folder holding policy.pt")
        return print_episodes(args.name, args.runs[0] / "policy.pt")
    if args.milestones:
        if not args.name:
            parser.error("--milestones needs NAME (a CSV under results/reference/)")
        path = REFERENCE / f"{args.name}.csv"
        if not path.is_file():
            parser.error(f"no reference curves {path}")
        print(milestones(pd.read_csv(path)).to_string(index=False))
        return 0
    if args.name:
        print(collect(args.name, args.runs))
    if args.figure:
        print(figure())
    return 0


if __name__ == "__main__":
    sys.exit(main())
