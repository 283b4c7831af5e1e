"""Protocols, assignment and the participant's plan."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from server.sim.parking import N_CANDIDATES
from server.study.assignment import condition_for, permuted_blocks
from server.study.plan import reset_options, steps, trial_plan
from server.study.protocol import ProtocolError, load_protocol, parse_protocol

PROTOCOLS = Path(__file__).resolve().parents[2] / "study_protocols"


@pytest.mark.parametrize("name", ["racing", "parking", "zpd_calibration",
                                  "zpd_calibration_parking", "demo"])
def test_shipped_protocols_are_valid(name: str) -> None:
    protocol, text = load_protocol(PROTOCOLS / f"{name}.yaml")
    assert text.startswith("#") and protocol.n_trials() >= 3


def test_racing_and_parking_follow_the_paper() -> None:
    racing, _ = load_protocol(PROTOCOLS / "racing.yaml")
    plan = trial_plan(racing, "psn")
    assert [(t.phase, t.assistance) for t in plan] == [
        ("baseline", "none")] * 2 + [("practice", "psn")] * 2 + [("evaluation", "none")] * 2
    assert racing.trial.time_limit_s == 180 and racing.assist.psn.beam == 5
    parking, _ = load_protocol(PROTOCOLS / "parking.yaml")
    plan = trial_plan(parking, "blended")
    assert Counter(t.phase for t in plan) == {"baseline": 2, "practice": 4, "evaluation": 2,
                                              "evaluation_ood": 2}
    assert {t.start_variant for t in plan if t.phase == "evaluation_ood"} == {
        "out_of_distribution"}
    assert parking.assist.psn.beam == 8 and parking.assist.blended.alpha == 0.8


def test_calibration_mix_is_shuffled_per_seed() -> None:
    cal, _ = load_protocol(PROTOCOLS / "zpd_calibration.yaml")
    orders = {tuple(t.assistance for t in trial_plan(cal, "blended", seed)) for seed in range(20)}
    assert len(orders) > 1
    assert all(Counter(o) == {"blended": 2, "none": 2} for o in orders)


def test_parking_calibration_starts_from_every_candidate_once() -> None:
    """`start: candidates`: the phase's trials start from the B = 8 start-of-parking states in
    turn, which the parking task accepts; other variants pass through unchanged."""
    from server.sim.parking import ParkingTask

    cal, _ = load_protocol(PROTOCOLS / "zpd_calibration_parking.yaml")
    plan = trial_plan(cal, "blended", seed=4)
    options = [reset_options(t) for t in plan]
    cells = [o["index"] for o in options]
    assert len(set(cells)) == 8 and all(0 <= c < N_CANDIDATES for c in cells)  # distinct cells
    other = [reset_options(t)["index"] for t in trial_plan(cal, "blended", seed=5)]
    assert other != cells  # each participant draws their own cells
    assert Counter(t.assistance for t in plan) == {"blended": 4, "none": 4}
    task = ParkingTask()
    state, _ = task.initial_state(None, options[5])  # type: ignore[arg-type]
    assert state.tolist() == task.parking_start_candidates[cells[5]].tolist()
    parking, _ = load_protocol(PROTOCOLS / "parking.yaml")
    assert {tuple(reset_options(t).items()) for t in trial_plan(parking, "psn")} == {
        (("start", "in_distribution"),), (("start", "out_of_distribution"),)}


def test_steps_cover_the_whole_way() -> None:
    demo, _ = load_protocol(PROTOCOLS / "demo.yaml")
    assert steps(demo) == ["consent", "instructions", "controls", "trial:0", "trial:1",
                           "trial:2", "questionnaire", "debrief"]


def test_assignment_balanced_and_reproducible() -> None:
    seq = permuted_blocks(["psn", "blended", "none"], 60, seed=11)
    assert Counter(seq) == {"psn": 20, "blended": 20, "none": 20}
    assert seq == permuted_blocks(["psn", "blended", "none"], 60, seed=11)
    assert seq != permuted_blocks(["psn", "blended", "none"], 60, seed=12)
    # every block of 6 is balanced, so any prefix is within 2 of balance
    for k in range(0, 60, 6):
        assert Counter(seq[k:k + 6]) == {"psn": 2, "blended": 2, "none": 2}
    assert [condition_for(["psn", "blended", "none"], i, 11) for i in range(60)] == seq


BAD = [
    ("task: flying", "task"),
    ("phases: [{name: baseline, trials: 0}]", "phases.0.trials"),
    ("conditions: [psn, psn]", "conditions must not repeat"),
    ("phases: [{name: calibration, trials: 2}]", "calibration phase needs a mix"),
    ("unknown_field: 1", "unknown_field"),
]


@pytest.mark.parametrize(("override", "expected"), BAD)
def test_invalid_protocol_names_field_and_problem(override: str, expected: str) -> None:
    base = {"name": "name: t", "task": "task: racing", "conditions": "conditions: [psn]",
            "texts": "texts: {consent: a, instructions: b}",
            "phases": "phases: [{name: baseline, trials: 1}]"}
    key = override.split(":")[0]
    base[key] = override
    text = "\n".join(base.values())
    with pytest.raises(ProtocolError) as info:
        parse_protocol(text, "x.yaml")
    assert str(info.value).startswith("x.yaml: ") and expected in str(info.value)


def test_broken_yaml_names_the_line() -> None:
    with pytest.raises(ProtocolError, match=r"x.yaml: line 2: not valid YAML"):
        parse_protocol("name: a\n  - : [\n", "x.yaml")
