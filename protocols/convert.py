"""Convert the reference curves that were cut by hand from old ``tatd train`` runs (``results/reference/
NAME.csv`` with the runs' commands in ``NAME.json``) into results stores the runner and the report read
(``results/reference/NAME/ARM/seed-S/``), and write the protocol that reruns each experiment
(``protocols/reference/NAME.toml``) where its arms share one budget and start from scratch (a warm start's
source state is not kept). Done once; kept for the record of how.

    python -m protocols.convert results/reference/her_fetchpush.csv [...]

Each run becomes the trial its command describes (``tatd train``'s flags as the one-trial protocol they
build today), labelled by its run folder's name without the seed (``push_idle_s0`` -> arm ``push_idle`` of
method ``her``), with the settings, id, command, commit and machine of the run, evaluated on the old
``tatd train``'s episodes (``eval.seed`` = ``envs.seeds.REFERENCE_EVAL``). A run that stopped before its
budget (a time box that was never resumed) is recorded ``interrupted`` at its last checkpoint.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from envs.seeds import REFERENCE_EVAL
from protocols import store
from protocols.spec import parse_protocol, registry_checker
from protocols.train_cli import parse_overrides, train_protocol
from protocols.trials import Trial, expand

PROTOCOLS = Path(__file__).resolve().parent / "reference"
"""Where the reference experiments' protocols go: ``protocols/reference/NAME.toml``."""


def _arm(run: str) -> str:
    return re.sub(r"_s\d+$", "", run)


def _train_args(command: str) -> Any:
    from protocols.cli import build_parser

    tokens = command.split()  # recorded as " ".join(sys.argv): no shell quoting to undo
    return build_parser().parse_args(tokens[tokens.index("train") :])


def _document(name: str, args: Any, arms: Mapping[str, Any], seeds: Sequence[int]) -> dict[str, Any]:
    """The protocol of ``arms`` (label -> their ``tatd train`` flags) with ``seeds``, all with ``args``'s
    budget and eval."""
    doc = train_protocol(args)  # what `tatd train` builds of these flags, with the reference's episodes
    doc["eval"]["seed"] = REFERENCE_EVAL
    return doc | {
        "name": name,
        "description": f"reference runs {name} (converted once from the hand-cut results/reference/{name}.csv)",
        "seeds": sorted(set(seeds)),
        "methods": {label: {"method": a.method, **parse_overrides(a.set)} for label, a in arms.items()},
    }


def _budget_key(args: Any) -> tuple[Any, ...]:
    return (args.env or args.task or "T", args.steps, args.eval_interval, args.eval_episodes, args.eval_task)


def convert(csv_path: Path, out: Path | None = None, protocols: Path = PROTOCOLS) -> list[Path]:
    """Write the store of one reference experiment; returns its trial folders."""
    import pandas as pd

    name = csv_path.stem
    out = out or csv_path.parent / name
    curves = pd.read_csv(csv_path)
    entries = json.loads(csv_path.with_suffix(".json").read_text())
    runs = []
    for entry in entries:
        args = _train_args(entry["command"])
        run = entry.get("run") or Path(args.out).name
        runs.append((run, args, entry))
    by_arm = {_arm(run): args for run, args, _ in runs}
    shared = len({_budget_key(a) for _, a, _ in runs}) == 1
    warm = any("init_from" in parse_overrides(a.set) for _, a, _ in runs)  # from states that are not kept
    if shared and not warm:
        doc = _document(name, runs[0][1], by_arm, [a.seed for _, a, _ in runs])
        protocols.mkdir(parents=True, exist_ok=True)
        (protocols / f"{name}.toml").write_text(_toml(doc))
    folders = []
    for run, args, entry in runs:
        label = _arm(run)
        doc = _document(name, args, {label: args}, [args.seed])
        (trial,) = [t for t in expand(parse_protocol(doc, f"{name}: {run}", registry_checker())) if t.seed == args.seed]
        rows = curves[curves["run"] == run].sort_values("step")
        folders.append(_write(out, trial, rows, entry, csv_path, list(by_arm)))
    return folders


def _write(out: Path, trial: Trial, rows: Any, entry: Mapping[str, Any], csv_path: Path, arms: Sequence[str]) -> Path:
    folder = out / trial.relpath
    evals: list[dict[str, Any]] = []
    for row in rows.to_dict("records"):
        clean: dict[str, Any] = {
            str(k): (None if isinstance(v, float) and v != v else v)
            for k, v in row.items()
            if k not in ("run", "seed")  # the trial folder says them
        }
        wall = round(float(clean.pop("minutes")) * 60, 3)
        evals.append({**clean, "wall_time_s": wall})
    last: dict[str, Any] = evals[-1] if evals else {}
    finished = bool(evals) and int(last["step"]) >= trial.total_steps
    record: dict[str, Any] = {
        "id": trial.id,
        "method": trial.method,
        "seed": trial.seed,
        "protocol": trial.protocol,
        "status": "done" if finished else "interrupted",
        "attempt": 1 + len(entry.get("resumes", [])),
        "settings": trial.settings,
        "trial": trial.to_json(),
        "command": entry["command"],
        "git_commit": entry.get("commit", "unknown"),
        "cpu": entry.get("machine", ""),
        "threads": 1,
        "env_steps": int(last.get("step", 0)),
        "final_success": last.get("success"),
        "checkpoints": len(evals),
        "wall_time_s": last.get("wall_time_s"),
        "converted_from": str(csv_path),
        "protocol_methods": list(arms),  # the report's order: the experiment's, as its runs were listed
        **{k: entry[k] for k in ("resumes", "warm_start") if k in entry},
    }
    if not finished:
        record["error"] = (
            f"stopped at step {record['env_steps']} of {trial.total_steps} (a time box never resumed); "
            "converted as it stood"
        )
    store.atomic_write_text(folder / store.EVALS_FILE, store.evals_csv(evals))
    store.atomic_write_json(folder / store.TRIAL_FILE, record)
    return folder


def _toml(doc: Mapping[str, Any]) -> str:
    """A protocol document as TOML (scalars, lists and one level of tables: what a protocol holds)."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return str(v).lower()
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, Sequence):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"# {doc['description']}; rerun: tatd run protocols/reference/{doc['name']}.toml"]
    lines += [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, Mapping)]
    for table in ("budget", "eval"):
        lines += ["", f"[{table}]", *(f"{k} = {value(v)}" for k, v in doc[table].items())]
    for label, settings in doc["methods"].items():
        lines += ["", f"[methods.{label}]", *(f"{k} = {value(v)}" for k, v in settings.items())]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    paths = [Path(a) for a in (argv if argv is not None else sys.argv[1:])]
    missing = [p for p in paths if not p.exists()]
    if missing:  # checked before any conversion: bad input writes nothing
        print(f"python -m protocols.convert: error: {missing[0]}: no such file or folder", file=sys.stderr)
        return 2
    for path in paths:
        for folder in convert(path):
            print(folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
