"""The synthetic drivers' learning rule on its own (no server): practice improves a driver, and
the same practice attributed to the driver at a high alpha improves it less (credit 1 - alpha)."""

from __future__ import annotations

import numpy as np
import pytest

from server.learners.driver import (
    ExpertReference,
    ParkingDriver,
    RacingDriver,
    draw_parking_driver,
    draw_racing_driver,
    make_driver,
)
from server.learners.offline import drive
from server.sim import Simulation, make_task


@pytest.fixture(scope="module")
def racing() -> tuple[object, ExpertReference]:
    task = make_task("racing")
    return task, ExpertReference(task)


def _statuses(
    task: object,
    ref: ExpertReference,
    alpha: float,
    pace: float,
    collide_at: set[int] | None = None,
) -> list[dict]:
    """A clean lap along the expert line at `pace` x expert speed, as 20 Hz statuses."""
    tr = task.track
    out, t, i, collisions = [], 0.0, 0, 0
    while i < tr.n - 1:
        xy = tr.centerline[i] + tr.normal_left[i] * ref.d[i]
        v = pace * ref.v[i]
        if collide_at and ref.segment(i) in collide_at and collisions == 0:
            collisions = 1
        out.append(
            {
                "type": "status",
                "phase": "driving",
                "t": t,
                "x": xy[0],
                "y": xy[1],
                "yaw": tr.heading[i],
                "speed": v,
                "collisions": collisions,
                "alpha": alpha,
                "outcome": {"off_track": False},
            }
        )
        t += 0.05
        i += max(1, int(round(v * 0.05 / tr.ds)))
    return out


def _practised(
    task: object, ref: ExpertReference, alpha: float, laps: int, collide_at: set[int] | None = None
) -> RacingDriver:
    d = RacingDriver(
        task,
        draw_racing_driver(np.random.default_rng(7), ref.n_segments),
        np.random.default_rng(0),
        ref=ref,
    )
    for _ in range(laps):
        d.reset()
        for s in _statuses(task, ref, alpha, 0.85, collide_at):
            d.observe(s)
        d.end_trial()
    return d


def test_credit_scales_with_one_minus_alpha(racing) -> None:
    task, ref = racing
    start = draw_racing_driver(np.random.default_rng(7), ref.n_segments)
    own, assisted = _practised(task, ref, 0.0, 3), _practised(task, ref, 0.8, 3)
    for name in ("pace", "line"):
        gain_own = getattr(own.skill, name).mean() - getattr(start, name).mean()
        gain_assisted = getattr(assisted.skill, name).mean() - getattr(start, name).mean()
        assert gain_own > 0.05 and 0.0 < gain_assisted < 0.4 * gain_own
    assert assisted.skill.practice_s == pytest.approx(0.2 * own.skill.practice_s, rel=1e-6)
    assert own.sigma < assisted.sigma < start.sigma0


def test_incidents_teach_caution_where_they_happen(racing) -> None:
    task, ref = racing
    start = draw_racing_driver(np.random.default_rng(7), ref.n_segments)
    hit = _practised(task, ref, 0.0, 2, collide_at={5})
    assert hit.skill.pace[5] < start.pace[5]  # slower where it crashed
    assert hit.skill.pace[20] > start.pace[20]  # faster where it went well
    cushioned = _practised(task, ref, 0.8, 2, collide_at={5})
    assert hit.skill.pace[5] < cushioned.skill.pace[5] < start.pace[5]


def _distance(task: object, ref: ExpertReference, driver: RacingDriver, seconds: float) -> float:
    """Track distance covered in `seconds` of an unassisted drive, learning switched off."""
    frozen = RacingDriver(task, driver.skill.copy(), np.random.default_rng(99), ref=ref)
    frozen.rates.eta_c = frozen.rates.eta_w = frozen.rates.eta_x = 0.0
    sim = Simulation(task)
    r = drive(sim, frozen, time_limit=seconds)
    return r.outcome["lap_progress"] + r.outcome["laps"]


def test_practice_in_the_simulation_improves_a_driver_less_at_high_alpha(racing) -> None:
    task, ref = racing
    sim = Simulation(task)
    drivers = {}
    for alpha in (0.0, 0.8):
        d = make_driver("racing", task, np.random.default_rng(3), ref)
        for k in range(3):  # the driver's own control; told that alpha of it was the assistant's
            drive(sim, d, reported_alpha=alpha, seed=k)
        drivers[alpha] = d
    novice = make_driver("racing", task, np.random.default_rng(3), ref)
    before = _distance(task, ref, novice, 60.0)
    own = _distance(task, ref, drivers[0.0], 60.0)
    assisted = _distance(task, ref, drivers[0.8], 60.0)
    assert own > before  # practice improves the driver
    assert own - before > assisted - before  # ... and improves it less at alpha = 0.8
    paces = [d.skill.pace.mean() for d in (drivers[0.0], drivers[0.8], novice)]
    assert paces[0] > paces[1] > paces[2]


def test_parking_driver_learns_its_manoeuvre_less_under_assistance() -> None:
    task = make_task("parking")
    sim = Simulation(task)
    out = {}
    for alpha in (0.0, 0.8):
        d = ParkingDriver(
            task, draw_parking_driver(np.random.default_rng(4)), np.random.default_rng(0)
        )
        for k in range(4):
            drive(
                sim,
                d,
                reported_alpha=alpha,
                options={"start": "in_distribution"},
                seed=k,
                time_limit=90.0,
            )
        out[alpha] = d.skill
    start = draw_parking_driver(np.random.default_rng(4))
    for name in ("b_x", "b_2"):
        assert (
            abs(getattr(out[0.0], name)) < abs(getattr(out[0.8], name)) < abs(getattr(start, name))
        )
    assert start.lock < out[0.8].lock < out[0.0].lock


def test_novices_differ_and_are_reproducible(racing) -> None:
    task, ref = racing
    a = [make_driver("racing", task, np.random.default_rng(s), ref).skill for s in range(5)]
    b = [make_driver("racing", task, np.random.default_rng(s), ref).skill for s in range(5)]
    assert len({round(s.pace.mean(), 6) for s in a}) == 5
    assert all(
        np.array_equal(x.pace, y.pace) and x.delay == y.delay for x, y in zip(a, b, strict=True)
    )
    with pytest.raises(ValueError, match="no synthetic driver"):
        make_driver("lunar", task, np.random.default_rng(0))
