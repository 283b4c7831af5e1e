"""`psnlab bench refit`'s synthetic learner: a refit on the learner's recent trials follows
their moving learnable region, the frozen population estimator falls behind."""

from __future__ import annotations

from server.bench import refit


def test_a_windowed_refit_follows_a_moving_learnable_region() -> None:
    rows = refit.run()
    assert rows[0]["corr_frozen"] > 0.9  # the cohort's region: the frozen estimator knows it
    later = rows[3:]  # the region has moved on by three steps or more
    for r in later:
        assert r["corr_window"] > 0.5 > r["corr_frozen"]
        assert r["peak_err_window_m"] < r["peak_err_frozen_m"] / 2
    # all of the learner's trials: better than frozen, but anchored to where they were
    assert sum(r["corr_refit"] for r in later) < sum(r["corr_window"] for r in later)
