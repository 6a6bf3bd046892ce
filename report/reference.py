"""Committed reference curves (``results/reference/``): small CSVs cut from ``tatd train --out`` runs, and
the figure of them shown in results/README.md, so anyone can compare their machine's curves with ours.

    python -m report.reference NAME RUN_DIR [RUN_DIR ...]   # writes results/reference/NAME.csv (+ .json)
    python -m report.reference --figure                      # results/reference/reference.png from all CSVs
    python -m report.reference --milestones NAME             # steps and minutes to 0.5 and 0.9, per run and stage

Probes of the runs' policies (their evaluation episodes, the two-cube probe) run policies, so they are
runner commands that store their output beside the policy: ``tatd probe episodes`` and ``tatd probe cubes``
(``protocols.probes``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m report.reference")
    parser.add_argument("name", nargs="?")
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--figure", action="store_true")
    parser.add_argument("--milestones", action="store_true", help="print NAME's milestones instead of collecting")
    args = parser.parse_args(argv)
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
