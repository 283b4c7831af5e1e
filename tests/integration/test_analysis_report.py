"""The HTML report and its CSV tables, on a generated study whose answer is known."""

from __future__ import annotations

import base64
import re
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import analysis
from analysis import plots
from analysis.gains import analyse
from analysis.report import build_report, main
from analysis.synth import SynthSpec, make_database


@pytest.fixture(scope="module")
def racing(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, int]:
    url = f"sqlite:///{tmp_path_factory.mktemp('report') / 'r.sqlite'}"
    (made,) = make_database(
        url, SynthSpec(task="racing", n_per_condition=10, samples_per_trial=300, seed=11)
    )
    return url, made.study_id


def test_report_is_self_contained_with_methods_and_tables(racing, tmp_path) -> None:
    url, sid = racing
    data = analysis.load(url, study_id=sid)
    out = build_report(data, tmp_path)
    doc = out.html.read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', doc)
    assert len(images) == 5  # bars, phi_zpd, paths, learning curves, what PSN did
    assert all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in images)
    assert 'src="http' not in doc and "<script" not in doc  # nothing fetched from elsewhere
    # methods: n per condition after exclusions, the exclusions, the tests used
    assert "Self-practice n = 9; Blended SA n = 10; PSN n = 10" in doc
    assert "1 participant(s) were excluded" in doc and "did not follow the instructions" in doc
    assert "Welch" in doc and "Holm" in doc and "Hedges" in doc
    names = {p.name for p in out.csv}
    assert {"gains.csv", "safety.csv", "tests.csv", "exclusions.csv"} <= names
    tests = pd.read_csv(tmp_path / "tests.csv")
    assert len(tests) == 15 and set(tests["metric"]) == {
        "lap_time_s",
        "dtw",
        "jerk",
        "collisions",
        "practice_collisions",
    }
    # the reported sentence for the PSN vs blended DTW gain matches the table
    row = tests[(tests.metric == "dtw") & (tests.a == "blended") & (tests.b == "psn")].iloc[0]
    assert row.p_holm < 0.05
    assert row.mean_diff < 0  # PSN's gain is the larger: the sentence says it from its side
    assert (
        f"PSN had larger DTW to expert gain than Blended SA ({row.mean_b:.3g} vs "
        f"{row.mean_a:.3g}; difference {-row.mean_diff:.3g}" in doc
    )
    assert f"t({row.df:.1f}) = {-row.t:.2f}" in doc


def test_bars_mark_significant_pairs_only(racing) -> None:
    url, sid = racing
    data = analysis.load(url, study_id=sid)
    res = analyse(data)
    fig = plots.gain_bars(res, data.conditions, metrics=["dtw", "jerk"], with_safety=False)
    marks = [t.get_text() for ax in fig.axes for t in ax.texts]
    t = res.tests[res.tests.metric.isin(["dtw", "jerk"])]
    assert sorted(marks) == sorted(t.loc[t.p_holm < 0.05, "stars"])
    assert marks and all(m in {"*", "**", "***"} for m in marks)
    # bar heights are the per-condition means of the non-excluded gains
    bars = [p.get_height() for p in fig.axes[0].patches]
    g = res.gains[(res.gains.metric == "dtw") & ~res.gains.excluded]
    means = g.groupby("condition", observed=True)["gain"].mean().reindex(data.conditions)
    assert np.allclose(bars, means.to_numpy())


def test_main_reads_the_configured_database(racing, tmp_path, monkeypatch) -> None:
    from server.config import get_settings

    url, sid = racing
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    try:
        html = main(sid, tmp_path / "out")
    finally:
        get_settings.cache_clear()
    assert html == tmp_path / "out" / "report.html" and html.stat().st_size > 50_000


@pytest.mark.browser
def test_report_renders_in_chromium(racing, tmp_path, artifacts: Path) -> None:
    url, sid = racing
    out = build_report(analysis.load(url, study_id=sid), tmp_path)
    shot = artifacts / "analysis_report.png"
    subprocess.run(
        [
            "/usr/bin/chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            f"--screenshot={shot}",
            "--window-size=1200,3000",
            out.html.resolve().as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    from matplotlib.image import imread

    img = imread(shot)
    assert img.shape[0] == 3000 and img.shape[1] == 1200
    # the page is not blank: the figures put colour on it (a blank page gives 0)
    rgb = img[..., :3]
    coloured = (rgb.max(axis=2) - rgb.min(axis=2)) > 0.2
    assert coloured.mean() > 0.02
