"""The committed reference curves are cut from `tatd train --out` runs with their provenance."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from report.reference import collect, figure


def _run(folder: Path, seed: int) -> Path:
    folder.mkdir()
    pd.DataFrame(
        {
            "step": [10, 20],
            "minutes": [0.1, 0.2],
            "success": [0.0, 0.5],
            "seed": seed,
            "stage": "A1",
            "delta": 0.005,
            "q_mean": [-1.0, -2.0],
        }
    ).to_csv(folder / "evals.csv", index=False)
    (folder / "run.json").write_text(json.dumps({"command": f"tatd train her --seed {seed}", "commit": "abc"}))
    return folder


def test_collect_keeps_the_reference_columns_and_provenance(tmp_path: Path) -> None:
    runs = [_run(tmp_path / "a", 0), _run(tmp_path / "b", 1)]
    path = collect("demo", runs, out=tmp_path / "ref")
    df = pd.read_csv(path)
    assert list(df.columns) == ["run", "step", "minutes", "success", "delta", "stage", "seed"]
    assert df["run"].tolist() == ["a", "a", "b", "b"] and df["success"].tolist() == [0.0, 0.5, 0.0, 0.5]
    meta = json.loads((tmp_path / "ref" / "demo.json").read_text())
    assert [m["command"] for m in meta] == ["tatd train her --seed 0", "tatd train her --seed 1"]
    assert figure(tmp_path / "ref").read_bytes().startswith(b"\x89PNG")
