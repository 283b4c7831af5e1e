"""The three ablations of PSN in LunarLander (methods.py): psn_w1_0, psn_phi_shuffled and
blended_matched, with the assistance level each student records (`alpha_mean`) and how the
study finds blended_matched's alpha."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from server.assist.zpd import MLPZPD
from server.learners.lunar import methods, study
from server.learners.lunar.ddqn import q_network
from server.learners.lunar.student import Student, StudentConfig

DOCS = Path(__file__).resolve().parents[2] / "docs"
TINY = StudentConfig(
    episodes=2,
    n_envs=2,
    eval_every=1,
    eval_episodes=1,
    final_eval_episodes=1,
    max_episode_steps=25,
    heatmap_at=1,
    zpd_epochs=5,
)


def test_the_method_lists() -> None:
    assert methods.METHODS[:5] == methods.PAPER_METHODS
    assert set(methods.ABLATIONS) == {"psn_w1_0", "psn_phi_shuffled", "blended_matched"}
    assert set(methods.SHARED_METHODS) == set(methods.PSN_METHODS) | {"blended", "blended_matched"}


def test_psn_w1_0_drops_only_the_phi_term() -> None:
    s = Student("psn_w1_0", 0, q_network(), TINY)
    assert s.psn == replace(TINY.psn, w1=0.0)
    assert s.psn.w2 == TINY.psn.w2 and s.psn.alpha == TINY.psn.alpha  # alpha' still tapers
    s.close()


def test_shuffled_phi_keeps_the_values_and_loses_the_information() -> None:
    rng = np.random.default_rng(0)
    visited = rng.normal(size=(4000, 8)).astype(np.float32)
    informative = lambda x: 1 / (1 + np.exp(-3 * np.asarray(x)[:, 0]))  # noqa: E731
    shuffled = methods.ShuffledPhi(informative, visited, seed=1)
    values = shuffled(visited)
    assert np.isin(values, informative(visited).astype(float)).all()  # values of the pool
    # the same distribution (a draw with replacement from the pool)
    assert abs(np.median(values) - np.median(informative(visited))) < 0.03
    # no information: unrelated to the feature phi was a function of
    assert abs(np.corrcoef(values, visited[:, 0])[0, 1]) < 0.05
    np.testing.assert_array_equal(shuffled(visited[:10]), values[:10])  # one value per state
    other = methods.ShuffledPhi(informative, visited, seed=2)(visited)
    assert np.mean(other == values) < 0.1  # the seed chooses the map
    with pytest.raises(ValueError, match="at least one"):
        methods.ShuffledPhi(informative, visited[:0], seed=1)


def _train(s: Student, episodes: int = 2) -> None:
    s.run(s.slots, iter(range(50, 50 + episodes)), episodes, assisted=True, learn=True)


def test_alpha_mean_is_the_mean_alpha_prime_of_training_steps() -> None:
    s = Student("psn", 0, q_network(), TINY)
    s.phi = lambda states: np.full(len(states), 0.3)
    _train(s)
    assert s.alpha_steps > 0
    assert s.alpha_sum / s.alpha_steps == pytest.approx(TINY.psn.alpha * 0.7)
    # evaluation steps are not counted
    n = s.alpha_steps
    s.evaluate(1, 900)
    assert s.alpha_steps == n
    s.close()
    matched = Student("blended_matched", 0, q_network(), replace(TINY, matched_alpha=0.07))
    _train(matched)
    assert matched.alpha == 0.07
    assert matched.alpha_sum / matched.alpha_steps == pytest.approx(0.07)
    matched.close()


def test_phi_shuffled_student_refits_and_shuffles_phi() -> None:
    s = Student("psn_phi_shuffled", 0, q_network(), TINY)
    res = s.learn()
    assert isinstance(s.phi, methods.ShuffledPhi) and isinstance(s.phi_fitted, MLPZPD)
    assert res["heatmap"] is None  # the heatmap is PSN's alone
    assert res["summary"]["pi_shared"] == "mixture_greedy_eps"
    assert 0 <= res["summary"]["alpha_mean"] <= TINY.psn.alpha + 1e-12
    s.close()


def test_blended_matched_reads_its_seeds_psn_alpha(tmp_path: Path) -> None:
    rows = [
        {"method": "psn", "seed": 0, "episodes": 300, "alpha_mean": 0.081, "pi_shared": "m"},
        {"method": "psn", "seed": 1, "episodes": 300, "alpha_mean": 0.093, "pi_shared": "m"},
        {"method": "psn", "seed": 0, "episodes": 60, "alpha_mean": 0.05, "pi_shared": "m"},
        {"method": "blended", "seed": 2, "episodes": 300, "alpha_mean": 0.1, "pi_shared": "m"},
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "results.csv", index=False)
    assert study.matched_alpha(tmp_path, 1, 300) == pytest.approx(0.093)
    assert study.matched_alpha(tmp_path, 0, 60) == pytest.approx(0.05)
    assert study.matched_alpha(tmp_path, 2, 300) is None  # no PSN student of seed 2
    assert study.matched_alpha(tmp_path / "nowhere", 0, 300) is None
    with pytest.raises(ValueError, match="matched-alpha"):  # nothing to match in this run
        study.main(seeds=3, episodes=300, workers=1, out=tmp_path, methods=("blended_matched",))


def test_the_study_does_not_mix_rows_into_the_earlier_results(tmp_path: Path) -> None:
    shutil.copy(DOCS / "lunar" / "results.csv", tmp_path / "results.csv")
    with pytest.raises(ValueError, match="earlier definitions"):
        study.main(seeds=1, episodes=2, workers=1, out=tmp_path, quiet=True)
