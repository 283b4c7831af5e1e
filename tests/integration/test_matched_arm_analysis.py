"""A study with the matched-assistance arm through the analysis: loaded in the conditions'
order (blended_matched beside blended), its gains computed and tested against every other
arm, and labelled in the figures; generated (analysis.synth) with a known answer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import analysis
from analysis.gains import analyse
from analysis.plots import CONDITION_LABEL
from analysis.synth import GAINS, GAINS_OOD, PRACTICE_COLLISIONS, SynthSpec, make_database
from server.config import ROOT

MATCHED = {"lap_time_s": 2.0, "dtw": 1.5, "jerk": 0.4, "collisions": 1.0}


def test_the_arm_is_analysed_beside_the_others(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'matched.sqlite'}"
    spec = SynthSpec(
        task="racing",
        n_per_condition=3,
        noise=0.0,
        samples_per_trial=120,
        gains={**GAINS["racing"], "blended_matched": MATCHED},
        gains_ood={**GAINS_OOD, "blended_matched": {}},
        practice_collisions={**PRACTICE_COLLISIONS["racing"], "blended_matched": 1.5},
        protocol_path=ROOT / "study_protocols" / "racing_matched.yaml",
    )
    (made,) = make_database(url, spec)
    data = analysis.load(url, study_id=made.study_id)
    assert data.conditions == ["none", "blended", "blended_matched", "psn"]
    assert "blended_matched" in data.trials["assistance"].cat.categories
    res = analyse(data)
    kept = res.gains[~res.gains["excluded"] & (res.gains["condition"] == "blended_matched")]
    assert len(kept) > 0
    for row in kept.itertuples():
        assert row.gain == pytest.approx(MATCHED[row.metric], abs=1e-9), row
    pairs = {frozenset((a, b)) for a, b in zip(res.tests["a"], res.tests["b"], strict=True)}
    assert {frozenset(("blended_matched", c)) for c in ("none", "blended", "psn")} <= pairs
    # its practice ticks: PSN's alpha' values, each held 0.5 s (30 samples at 60 Hz)
    practice = data.trials[(data.trials["assistance"] == "blended_matched")]["trial_id"]
    s = data.load_samples(columns=["trial_id", "tick", "alpha"], trial_ids=practice.tolist())
    for _, tr in s.groupby("trial_id"):
        held = tr.sort_values("tick")["alpha"].to_numpy().reshape(-1, 30)
        assert (held == held[:, :1]).all() and len(np.unique(held[:, 0])) > 1
    assert CONDITION_LABEL["blended_matched"] == "Matched α"
