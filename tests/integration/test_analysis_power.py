"""Resampling power: a large constructed effect needs few participants, no effect never gets
there, and the false-positive rate of the resampled Welch test stays near alpha."""

from __future__ import annotations

import numpy as np

import analysis
from analysis.power import _power, power_table
from analysis.synth import SynthSpec, make_database


def test_power_follows_the_constructed_effects(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'p.sqlite'}"
    gains = {
        "none": {"lap_time_s": 0.0, "dtw": 0.0, "jerk": 0.0, "collisions": 0.0},
        "blended": {"lap_time_s": 0.0, "dtw": 0.0, "jerk": 0.0, "collisions": 0.0},
        "psn": {"lap_time_s": 0.0, "dtw": 12.0, "jerk": 0.0, "collisions": 0.0},
    }
    (made,) = make_database(
        url, SynthSpec(task="racing", n_per_condition=12, gains=gains, samples_per_trial=0, seed=4)
    )
    table = power_table(analysis.load(url), n_grid=(5, 10, 20, 40), sims=300)
    big = table[(table.metric == "dtw") & (table.b == "psn")]
    assert (big["n_for_80"] <= 10).all() and (big["power_n40"] > 0.99).all()
    null = table[(table.metric == "jerk")]
    assert null["n_for_80"].isna().all()


def test_resampled_welch_keeps_alpha_without_an_effect() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 400), rng.normal(0, 1, 400)
    b += a.mean() - b.mean()  # identical means: every rejection is a false positive
    rate = _power(a, b, 20, 4000, 0.05, np.random.default_rng(1))
    assert 0.03 < rate < 0.07
