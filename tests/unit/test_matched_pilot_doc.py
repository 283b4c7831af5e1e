"""docs/simulated_studies.md states the four-arm racing pilot's results: its table must be the
report's summaries committed beside it (docs/simulated/racing_matched_pilot/), so the page
cannot drift from the data it cites."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

DOCS = Path(__file__).resolve().parents[2] / "docs"
PILOT = DOCS / "simulated" / "racing_matched_pilot"
ARMS = ["none", "blended", "blended_matched", "psn"]
ROWS = {  # the page's row name: (metric of gain_summary.csv, digits)
    "collision gain": ("collisions", 1),
    "DTW-to-expert gain": ("dtw", 1),
    "control-jerk gain": ("jerk", 2),
    "lap-time gain (s)": ("lap_time_s", 1),
}


def _row(name: str) -> list[tuple[float, float]]:
    text = (DOCS / "simulated_studies.md").read_text()
    section = text[text.index("matched-assistance arm, 16 participants") :]
    line = next(ln for ln in section.splitlines() if ln.startswith(f"| {name} |"))
    cells = [c.strip().replace("−", "-") for c in line.strip().strip("|").split("|")][1:]
    return [tuple(float(x) for x in re.split(r"\s*±\s*", c)) for c in cells]  # type: ignore[misc]


def test_the_pilot_has_four_arms_of_four() -> None:
    gains = pd.read_csv(PILOT / "gain_summary.csv")
    assert sorted(gains.condition.unique()) == sorted(ARMS)
    assert (gains.n == 4).all()


def test_the_table_is_the_reports_summaries() -> None:
    gains = pd.read_csv(PILOT / "gain_summary.csv")
    for name, (metric, digits) in ROWS.items():
        sub = gains[gains.metric == metric].set_index("condition")
        for arm, (mean, se) in zip(ARMS, _row(name), strict=True):
            assert mean == round(sub.loc[arm, "mean"], digits), (name, arm)
            assert se == round(sub.loc[arm, "se"], digits), (name, arm)
    safety = pd.read_csv(PILOT / "safety_summary.csv").set_index("condition")
    for arm, (mean, se) in zip(ARMS, _row("practice collisions"), strict=True):
        assert (mean, se) == (round(safety.loc[arm, "mean"], 2), round(safety.loc[arm, "se"], 2))


def test_no_pair_differs_as_the_page_says() -> None:
    tests = pd.read_csv(PILOT / "tests.csv")
    assert (tests.p_holm >= 0.05).all()
