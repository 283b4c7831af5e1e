"""The study end to end in its smoke configuration: 1 seed, a few short episodes, every method,
the CSV files and the figures (`psnlab lunar` calls the same `main`)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from server.learners.lunar import study
from server.learners.lunar.methods import METHODS
from server.learners.lunar.student import StudentConfig

SMOKE = StudentConfig(n_envs=2, eval_every=2, eval_episodes=2, final_eval_episodes=2,
                      max_episode_steps=150, heatmap_at=2, zpd_epochs=50)


def test_smoke_study_writes_results_and_figures(tmp_path: Path) -> None:
    results = study.main(seeds=1, episodes=4, workers=1, out=tmp_path, config=SMOKE, quiet=True)
    assert sorted(results.method) == sorted(METHODS)
    assert (results.episodes == 4).all() and (results.env_steps > 0).all()
    assert results.landing_rate.between(0, 1).all()
    assert (results.crashes <= 4).all()
    none = results.set_index("method").loc["none"]
    assert none.assisted_return == none.unassisted_return  # no assistance exists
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
