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


@pytest.mark.parametrize(
    "name", ["racing", "parking", "zpd_calibration", "zpd_calibration_parking", "demo"]
)
def test_shipped_protocols_are_valid(name: str) -> None:
    protocol, text = load_protocol(PROTOCOLS / f"{name}.yaml")
    assert text.startswith("#") and protocol.n_trials() >= 3


def test_racing_and_parking_follow_the_paper() -> None:
    racing, _ = load_protocol(PROTOCOLS / "racing.yaml")
    plan = trial_plan(racing, "psn")
    assert [(t.phase, t.assistance) for t in plan] == [("baseline", "none")] * 2 + [
        ("practice", "psn")
    ] * 2 + [("evaluation", "none")] * 2
    assert racing.trial.time_limit_s == 180 and racing.assist.psn.beam == 5
    parking, _ = load_protocol(PROTOCOLS / "parking.yaml")
    plan = trial_plan(parking, "blended")
    assert Counter(t.phase for t in plan) == {
        "baseline": 2,
        "practice": 4,
        "evaluation": 2,
        "evaluation_ood": 2,
    }
    assert {t.start_variant for t in plan if t.phase == "evaluation_ood"} == {"out_of_distribution"}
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
        (("start", "in_distribution"),),
        (("start", "out_of_distribution"),),
    }


def test_steps_cover_the_whole_way() -> None:
    demo, _ = load_protocol(PROTOCOLS / "demo.yaml")
    assert steps(demo) == [
        "consent",
        "instructions",
        "controls",
        "trial:0",
        "trial:1",
        "trial:2",
        "questionnaire",
        "debrief",
    ]


def test_assignment_balanced_and_reproducible() -> None:
    seq = permuted_blocks(["psn", "blended", "none"], 60, seed=11)
    assert Counter(seq) == {"psn": 20, "blended": 20, "none": 20}
    assert seq == permuted_blocks(["psn", "blended", "none"], 60, seed=11)
    assert seq != permuted_blocks(["psn", "blended", "none"], 60, seed=12)
    # every block of 6 is balanced, so any prefix is within 2 of balance
    for k in range(0, 60, 6):
        assert Counter(seq[k : k + 6]) == {"psn": 2, "blended": 2, "none": 2}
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
    base = {
        "name": "name: t",
        "task": "task: racing",
        "conditions": "conditions: [psn]",
        "texts": "texts: {consent: a, instructions: b}",
        "phases": "phases: [{name: baseline, trials: 1}]",
    }
    key = override.split(":")[0]
    base[key] = override
    text = "\n".join(base.values())
    with pytest.raises(ProtocolError) as info:
        parse_protocol(text, "x.yaml")
    assert str(info.value).startswith("x.yaml: ") and expected in str(info.value)


def test_broken_yaml_names_the_line() -> None:
    with pytest.raises(ProtocolError, match=r"x.yaml: line 2: not valid YAML"):
        parse_protocol("name: a\n  - : [\n", "x.yaml")


# -- every protocol field reaches the trial it governs, or is refused at load ----------------


def _protocol(task: str = "racing", extra: str = "", phases: str = "[{name: baseline}]") -> str:
    return (
        f"name: t\ntask: {task}\nconditions: [none]\ntexts: {{consent: a, instructions: b}}\n"
        f"phases: {phases}\n{extra}"
    )


def _refused(text: str) -> str:
    with pytest.raises(ProtocolError) as info:
        parse_protocol(text, "x.yaml")
    assert str(info.value).startswith("x.yaml: ")
    return str(info.value)


def test_a_parking_trial_runs_to_the_protocols_time_limit_when_nobody_parks() -> None:
    """parking.yaml says 180 s (and tells participants "3 minutes"): built through
    `task_kwargs`, the task is not done before 180 s of simulated time and ends at it."""
    import numpy as np

    from server.sim import Simulation, make_task

    parking, _ = load_protocol(PROTOCOLS / "parking.yaml")
    assert parking.trial.time_limit_s == 180
    sim = Simulation(make_task(parking.task, **parking.task_kwargs()))
    info = sim.reset(seed=1, options=reset_options(trial_plan(parking, "none")[0]))
    zero = np.zeros(3)
    while not info.done:
        assert info.t < 180.0, info.outcome
        info = sim.step(zero)
    sim.close()
    assert info.t == pytest.approx(180.0) and info.outcome["timed_out"]
    assert not info.outcome["parked"] and not info.outcome["left_street"]


def test_racing_laps_in_the_protocol_make_the_task_need_that_many_laps() -> None:
    import numpy as np

    from server.sim import Simulation, make_task
    from server.sim.driver import PathFollower
    from server.sim.raceline import speed_profile

    proto = parse_protocol(_protocol(extra="trial: {time_limit_s: 400, laps: 2}"))
    assert proto.task_kwargs() == {"time_limit": 400.0, "laps": 2}
    task = make_task(proto.task, **proto.task_kwargs())
    assert (task.laps, task.time_limit) == (2, 400.0)
    sim = Simulation(task)
    line = task.track.offset_line(np.zeros(task.track.n))
    driver = PathFollower(line, speed_profile(line, task.params, 0.85), task.params)
    info = sim.reset()
    laps_seen = []
    while not info.done:
        info = sim.step(driver(info.state))
        if not laps_seen or laps_seen[-1] != info.outcome["laps"]:
            laps_seen.append(info.outcome["laps"])
    sim.close()
    assert laps_seen == [0, 1, 2]  # one lap did not end the trial; the second did
    assert not info.outcome["timed_out"] and len(info.outcome["lap_times"]) == 2


def test_parking_refuses_laps() -> None:
    msg = _refused(_protocol("parking", "trial: {laps: 2}"))
    assert "trial.laps" in msg and "no laps" in msg
    assert "laps" not in parse_protocol(_protocol("parking", "trial: {laps: 1}")).task_kwargs()


@pytest.mark.parametrize(
    ("task", "start"),
    [
        ("parking", "default"),
        ("parking", "in_distribution"),
        ("parking", "out_of_distribution"),
        ("parking", "candidates"),
        ("racing", "default"),
    ],
)
def test_each_start_variant_reaches_a_reset_the_task_accepts(task: str, start: str) -> None:
    import numpy as np

    from server.sim import make_task

    phases = f"[{{name: baseline, trials: 2, start: {start}}}]"
    proto = parse_protocol(_protocol(task, phases=phases))
    t = make_task(proto.task, **proto.task_kwargs())
    for spec in trial_plan(proto, "none"):
        options = reset_options(spec)
        assert (options is None) == (start == "default")
        state, _ = t.initial_state(np.random.default_rng(0), options)
        assert state.shape == (7,)


@pytest.mark.parametrize("start", ["in_distribution", "out_of_distribution", "candidates"])
def test_racing_refuses_parking_start_variants(start: str) -> None:
    msg = _refused(_protocol("racing", phases=f"[{{name: baseline, start: {start}}}]"))
    assert "phases.0.start" in msg and "racing" in msg and "allowed: default" in msg


# -- task_options: a strict per-task schema; no paths, no aliases, bounded -------------------


def test_a_shipped_track_by_name_builds_the_task() -> None:
    from server.sim import make_task

    proto = parse_protocol(_protocol(extra="task_options: {track: psn_park}"))
    assert proto.task_kwargs()["track"] == "psn_park"
    assert make_task(proto.task, **proto.task_kwargs()).track.name == "psn_park"


@pytest.mark.parametrize(
    ("task", "options", "expected"),
    [
        ("racing", "{foo: 1}", "unknown key 'foo' for the racing task (allowed: track)"),
        (
            "parking",
            "{track: psn_park}",
            "unknown key 'track' for the parking task (allowed: none)",
        ),
        ("racing", "{track_csv: /etc/passwd}", "unknown key 'track_csv'"),
        ("racing", "{track: /etc/passwd}", "unknown track (shipped: psn_park)"),
        ("racing", "{time_limit: 90}", "set trial.time_limit_s instead"),
        ("racing", "{laps: 3}", "set trial.laps instead"),
        ("parking", "{time_limit: 90}", "set trial.time_limit_s instead"),
    ],
)
def test_hostile_task_options_are_refused_at_load(task: str, options: str, expected: str) -> None:
    msg = _refused(_protocol(task, f"task_options: {options}"))
    assert "task_options" in msg and expected in msg
    assert "/etc/passwd" not in msg and "root:" not in msg  # a path's name or content is not echoed


def test_yaml_aliases_are_refused() -> None:
    """736 bytes of nested aliases would expand to a million leaves of stored JSON."""
    rows = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    rows += [f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 10)}]" for k in range(1, 6)]
    bomb = "task_options:\n" + "".join(f"  {r}\n" for r in rows)
    msg = _refused(_protocol(extra=bomb))
    assert "YAML aliases (&/*) are not allowed" in msg and "line " in msg
    assert "line 7: YAML aliases" in _refused(_protocol(extra="x: &t [1]\ny: *t\n"))


def test_protocol_text_is_bounded() -> None:
    msg = _refused(_protocol(extra="# " + "x" * (256 * 1024) + "\n"))
    assert "over 256 KiB" in msg
    assert "nested too deeply" in _refused("name: " + "[" * 1000)


def test_system_check_and_trial_exclusions_are_protocol_fields() -> None:
    base = (
        "name: x\ntask: racing\nconditions: [none]\ntexts: {consent: c, instructions: i}\n"
        "phases: [{name: baseline}]\n"
    )
    p = parse_protocol(base)
    # defaults: the screening thresholds, and only a flag below them (the demo runs anywhere)
    assert (p.system_check.min_fps, p.system_check.max_rtt_ms) == (30.0, 150.0)
    assert p.system_check.below == "allow" and p.exclude_trials_if is None
    p = parse_protocol(
        base + "system_check: {min_fps: 20, below: exclude}\n"
        "exclude_trials_if: {fps_p5_below: 20, latency_ms_above: 250}\n"
    )
    assert p.system_check.below == "exclude" and p.exclude_trials_if.fps_p5_below == 20
    for extra, problem in (
        ("system_check: {below: maybe}", "system_check.below"),
        ("system_check: {min_fps: -1}", "system_check.min_fps"),
        ("exclude_trials_if: {fps_below: 3}", "exclude_trials_if.fps_below"),
        ("exclude_trials_if: {focus_losses_above: -1}", "exclude_trials_if.focus_losses_above"),
    ):
        with pytest.raises(ProtocolError, match=problem.replace(".", r"\.")):
            parse_protocol(base + extra + "\n", "t.yaml")
