"""The study end to end in its smoke configuration: 1 seed, a few short episodes, every method
(the paper's five and the three ablations), the CSV files and the figures (`psnlab lunar` calls
the same `main`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from server.assist.psn_discrete import PI_SHARED
from server.learners.lunar import study
from server.learners.lunar.methods import METHODS, SHARED_METHODS
from server.learners.lunar.student import StudentConfig

SMOKE = StudentConfig(
    n_envs=2,
    eval_every=2,
    eval_episodes=2,
    final_eval_episodes=2,
    max_episode_steps=150,
    heatmap_at=2,
    zpd_epochs=50,
)


def test_smoke_study_writes_results_and_figures(tmp_path: Path) -> None:
    results = study.main(seeds=1, episodes=4, workers=1, out=tmp_path, config=SMOKE, quiet=True)
    assert sorted(results.method) == sorted(METHODS)
    assert (results.episodes == 4).all() and (results.env_steps > 0).all()
    assert results.landing_rate.between(0, 1).all()
    assert (results.crashes <= 4).all()
    by = results.set_index("method")
    none = by.loc["none"]
    assert none.assisted_return == none.unassisted_return  # no assistance exists
    # one shared policy, named, for PSN, its ablations and blended; none for the others
    assert set(by.loc[list(SHARED_METHODS), "pi_shared"]) == {PI_SHARED}
    assert by.drop(list(SHARED_METHODS)).pi_shared.isna().all()
    assert by.loc["blended_matched", "alpha_mean"] == pytest.approx(by.loc["psn", "alpha_mean"])
    assert by.loc["blended", "alpha_mean"] == pytest.approx(SMOKE.alpha)
    curves = pd.read_csv(tmp_path / "curves.csv")
    assert set(curves.episode) == {2, 4}
    for png in ("lunar_results.png", "lunar_curves.png", "lunar_phi_heatmap.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    # a rerun finds every student done and adds nothing
    study.main(seeds=1, episodes=4, workers=1, out=tmp_path, config=SMOKE, quiet=True)
    assert len(pd.read_csv(tmp_path / "results.csv")) == len(METHODS)


def test_bad_arguments_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least 1"):
        study.main(seeds=0, episodes=4, workers=1, out=tmp_path)
    with pytest.raises(ValueError, match="unknown methods"):
        study.main(seeds=1, episodes=4, workers=1, out=tmp_path, methods=("psn", "copilot"))


def test_welch_tests_compare_methods_over_seeds() -> None:
    from scipy import stats as sps

    from server.learners.lunar.plots import welch_tests

    rng = np.random.default_rng(3)
    rows = [
        {
            "method": m,
            "seed": s,
            "unassisted_return": base + rng.normal(0, 10),
            "landing_rate": rng.uniform(),
            "assisted_return": rng.normal(),
            "crashes": s,
        }
        for m, base in (("psn", 150.0), ("none", 20.0), ("reddy", 0.0))
        for s in range(4)
    ]
    r = pd.DataFrame(rows)
    t = welch_tests(r)
    row = t[(t.metric == "unassisted_return") & (t.a == "psn") & (t.b == "none")].iloc[0]
    ref = sps.ttest_ind(
        r[r.method == "psn"].unassisted_return,
        r[r.method == "none"].unassisted_return,
        equal_var=False,
    )
    assert row.p == pytest.approx(ref.pvalue, rel=1e-10) and row.mean_diff > 100
    assert set(t.metric) == {"unassisted_return", "landing_rate", "assisted_return", "crashes"}
    assert len(t) == 4 * 3  # every metric x every pair of the three methods
