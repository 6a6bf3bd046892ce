"""The reference experiments (``results/reference/NAME/``, stores the runner and ``tatd report`` read; each
with its protocol in ``protocols/reference/NAME.toml`` where it can be rerun) and the figure of them shown
in results/README.md, so anyone can compare their machine's curves with ours.

    python -m report.reference --figure            # results/reference/reference.png from every store there
    python -m report.reference --milestones NAME   # steps and minutes to 0.5 and 0.9, per run and stage
    python -m report.reference --last STORE        # each run's last checkpoint and best stage success (a screen)

The stores were converted once from the CSVs cut by hand from old ``tatd train`` runs (``protocols.convert``);
a new experiment is a protocol run into a store of its own. Probes of the runs' policies are runner commands
(``tatd probe``) that store their output beside the policy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from protocols import store

REFERENCE = Path("results/reference")


def runs(root: Path) -> pd.DataFrame:
    """Every checkpoint of the store ``root``, one row each, as the figure and the milestones read them:
    ``run`` (``ARM_sSEED``), ``step``, ``minutes`` (wall), the scores and diagnostics of ``evals.csv``."""
    from report.load import load_store

    _, evals = load_store(root)
    evals = evals.assign(run=[f"{m}_s{s}" for m, s in zip(evals["method"], evals["seed"], strict=True)])
    return evals.assign(minutes=evals["wall_time_s"] / 60).drop(columns=["method", "status"])


def warm_started(root: Path) -> set[str]:
    """The runs of the store ``root`` that started from another run's saved state (``init_from``)."""
    out = set()
    for state in store.scan(root):
        record = state.record
        config = record.get("settings", {}).get("config", {})
        if record.get("warm_start") or config.get("init_from") or "init_from=" in str(record.get("command", "")):
            out.add(f"{state.method}_s{state.seed}")
    return out


def experiments(folder: Path = REFERENCE) -> list[Path]:
    """The stores in ``folder`` (sub-folders holding ``METHOD/seed-S/trial.json``), by name."""
    return sorted(p for p in folder.iterdir() if p.is_dir() and any(p.glob(f"*/seed-*/{store.TRIAL_FILE}")))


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


LAST_COLUMNS = ("step", "stage", "delta", "success", "success_stage", "success_5cm_stage", "dist_cube1_stage",
                "dist_cube2_stage", "moved_cube2_stage", "train_success")  # fmt: skip
"""What :func:`last_checkpoints` shows of each run: its scores and the per-cube why, on the current stage."""


def last_checkpoints(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its last checkpoint (:data:`LAST_COLUMNS` where recorded) and its best success on
    the current stage so far: the table of a screen, read from its store."""
    rows = []
    for run, part in df.sort_values("step").groupby("run", sort=True):
        last = part.iloc[-1]
        row = {"run": run, **{c: last[c] for c in LAST_COLUMNS if c in part}}
        row["best_success_stage"] = float(part["success_stage"].max())
        rows.append(row)
    return pd.DataFrame(rows)


def figure(folder: Path = REFERENCE) -> Path:
    """One panel per reference store: success at the nominal threshold against wall minutes, one line per run;
    on two-cube runs (a ``delta`` column) a dotted twin shows the 5 cm diagnostic where it was recorded, and
    on curriculum runs a dashed twin the success on the current stage, with a grey line at each switch.
    A run warm-started from another's state is marked ``*``: its minutes and steps count from its own start."""
    from matplotlib.figure import Figure

    stores = experiments(folder)
    ncols = min(3, len(stores))
    nrows = -(-len(stores) // ncols)
    fig = Figure(figsize=(4.6 * ncols, 3.4 * nrows))  # not pyplot's: nothing is left open
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax in axes.flat[len(stores) :]:
        ax.set_visible(False)
    for ax, root in zip(axes.flat, stores, strict=False):
        df = runs(root)
        two_cube = df["stage"].isin(("A1", "A2", "T")).any()  # a two-cube run: its stages are the tasks
        twins: set[str] = set()  # the dotted and dashed twins take their run's colour, named once per panel
        warm = warm_started(root)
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
        ax.set(title=root.name, xlabel=xlabel, ylabel="eval success", ylim=(-0.03, 1.03))
        for ls, what in ((":", "dotted: within 5 cm"), ("--", "dashed: on the stage")):
            if ls in twins:
                ax.plot([], [], ls=ls, color="grey", label=what)
        ax.legend(fontsize=6 if df["run"].nunique() > 6 else 7, ncol=2 if df["run"].nunique() > 6 else 1)
    fig.tight_layout()
    path = folder / "reference.png"
    fig.savefig(path, dpi=110)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m report.reference")
    parser.add_argument("--figure", action="store_true", help=f"redraw {REFERENCE / 'reference.png'}")
    parser.add_argument("--milestones", metavar="NAME", help=f"print the milestones of the store {REFERENCE}/NAME")
    parser.add_argument("--last", metavar="STORE", type=Path, help="print each run's last checkpoint in STORE")
    args = parser.parse_args(argv)
    if args.last:
        if not args.last.is_dir():
            parser.error(f"no store {args.last}")
        print(last_checkpoints(runs(args.last)).round(3).to_string(index=False))
    if args.milestones:
        root = REFERENCE / args.milestones
        if not root.is_dir():
            parser.error(f"no reference store {root}")
        print(milestones(runs(root)).to_string(index=False))
    if args.figure:
        print(figure())
    return 0


if __name__ == "__main__":
    sys.exit(main())
