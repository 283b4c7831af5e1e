"""docs/simulated_studies.md states the committed LunarLander sweep's results: its table must be
what `sweep.summarise` computes from docs/sweeps/lunar_blended_alpha/sweep.csv, so the page
cannot drift from the rows it cites."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd
import yaml

from server.learners.lunar.sweep import points_of, summarise

DOCS = Path(__file__).resolve().parents[2] / "docs"
SWEEP = DOCS / "sweeps" / "lunar_blended_alpha"
COLUMNS = ["unassisted_return", "landing_rate", "assisted_return", "crashes"]


def _rows() -> pd.DataFrame:
    return pd.read_csv(SWEEP / "sweep.csv")


def test_the_committed_sweep_is_whole() -> None:
    spec = yaml.safe_load((DOCS / "sweeps" / "lunar_blended_alpha.yaml").read_text())
    rows = _rows()
    assert (rows.episodes == spec["episodes"]).all()
    assert len(rows) == len(points_of(spec)) * spec["seeds"]
    assert not rows.duplicated(["params", "seed"]).any()
    assert set(rows.param_alpha) == set(spec["grid"]["alpha"])


def test_the_table_is_computed_from_the_rows() -> None:
    summary = summarise(_rows()).set_index("params")
    lines = (DOCS / "simulated_studies.md").read_text().splitlines()
    for key, row in summary.iterrows():
        alpha = json.loads(str(key))["alpha"]
        line = next(ln for ln in lines if ln.startswith(f"| {alpha:g} | "))
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        assert int(cells[1]) == row["n"]
        for col, cell in zip(COLUMNS, cells[2:], strict=True):
            mean, se = (float(x) for x in re.split(r"\s*±\s*", cell.replace("−", "-")))
            digits = 2 if col == "landing_rate" else 1
            assert mean == round(row[f"{col}_mean"], digits), (alpha, col)
            assert se == round(row[f"{col}_se"], digits), (alpha, col)
