"""docs/lunar.md states the committed study's results: its table must be what the code computes
from docs/lunar/results.csv (and its tests from the same file), so the page cannot drift from
the data it cites. That study was made with the earlier definitions (the paper's five methods,
no ablations, no pi_shared column); the page labels it so."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

from server.learners.lunar.methods import PAPER_METHODS
from server.learners.lunar.plots import summary_table, welch_tests

DOCS = Path(__file__).resolve().parents[2] / "docs"
ROW_NAMES = {
    "none": "none",
    "blended": "blended (α = 0.1)",
    "bragg": "Bragg et al. 2020",
    "reddy": "Reddy et al. 2018",
    "psn": "**PSN**",
}


def _results() -> pd.DataFrame:
    return pd.read_csv(DOCS / "lunar" / "results.csv")


def _cells(line: str) -> list[str]:
    return [c.strip().strip("*").replace("−", "-") for c in line.strip().strip("|").split("|")]


def test_the_committed_study_is_whole() -> None:
    res = _results()
    assert (res.episodes == 300).all()
    assert sorted(res.groupby("method").seed.nunique().items()) == sorted(
        (m, 10) for m in PAPER_METHODS
    )
    assert not res.duplicated(["method", "seed"]).any()
    assert "pi_shared" not in res.columns  # the earlier definitions


def test_the_table_is_computed_from_the_results() -> None:
    table = summary_table(_results())
    lines = (DOCS / "lunar.md").read_text().splitlines()
    cols = ["unassisted_return", "landing_rate", "assisted_return"]
    for method, name in ROW_NAMES.items():
        row = next(ln for ln in lines if ln.startswith(f"| {name} |"))
        cells = _cells(row)[1:]
        for col, cell in zip([*cols, "assisted_landing_rate", "crashes"], cells, strict=False):
            if col == "assisted_landing_rate":
                continue  # not in summary_table: checked below from the raw file
            mean, se = (float(x) for x in re.split(r"\s*±\s*", cell))
            digits = 3 if col == "landing_rate" else 1
            assert mean == round(table.loc[method, (col, "mean")], digits), (method, col)
            assert se == round(table.loc[method, (col, "se")], digits), (method, col)
        alr = _results().query("method == @method").assisted_landing_rate
        assert float(cells[3].split("±")[0]) == round(alr.mean(), 3), method


def test_the_welch_tests_are_computed_from_the_results() -> None:
    tests = welch_tests(_results())
    committed = pd.read_csv(DOCS / "lunar" / "tests.csv")
    merged = tests.merge(committed, on=["metric", "a", "b"], suffixes=("", "_doc"))
    assert len(merged) == len(committed) == len(tests)
    assert (merged.p - merged.p_doc).abs().max() < 1e-9
    assert (merged.stars == merged.stars_doc).all()
