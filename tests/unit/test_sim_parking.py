"""Parking: the street, the 13 m gap, start poses, candidates, success rule, and a scripted
manoeuvre that parks without collisions."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim import make_task, metrics
from server.sim.parking import GAP, ParkingTask
from server.sim.parking_script import ParkingManeuver
from server.sim.simulation import Simulation
from server.sim.vehicle import VX, YAW, X, Y


@pytest.fixture(scope="module")
def sim() -> Simulation:
    s = Simulation(make_task("parking"))
    yield s
    s.close()


def test_two_parked_cars_leave_a_13_m_gap() -> None:
    task = ParkingTask()
    geo = task.geometry()
    cars = sorted((b for b in geo.boxes if b.kind == "parked_car" and b.y < 3), key=lambda b: b.x)
    rear = max((b for b in cars if b.x < 0), key=lambda b: b.x)
    front = min((b for b in cars if b.x > 0), key=lambda b: b.x)
    assert (front.x - front.length / 2) - (rear.x + rear.length / 2) == pytest.approx(GAP)
    assert any(b.kind == "curb" for b in geo.boxes)
    assert len(geo.markings) >= 4  # a multi-lane street


def test_start_poses_differ_in_heading() -> None:
    task = ParkingTask()
    ind = task.start_states("in_distribution", 50, seed=1)
    ood = task.start_states("out_of_distribution", 50, seed=1)
    assert np.abs(ind[:, YAW]).max() <= np.deg2rad(5) + 1e-12
    assert np.abs(ood[:, YAW]).min() >= np.deg2rad(15) - 1e-12
    assert (ood[:, YAW] > 0).any() and (ood[:, YAW] < 0).any()
    assert task.parking_start_candidates.shape == (18, 7)  # the approach region's cells
    with pytest.raises(ValueError, match="start kind"):
        task.start_states("sideways")


def test_success_needs_position_heading_and_standstill(sim: Simulation) -> None:
    task = sim.task
    state = np.zeros(7)
    state[X], state[Y] = task.spot.x, task.spot.y
    assert sim.reset(options={"state": state}).outcome["phase"] == "parking"
    assert sim.step([0.0, 0.0, 0.0]).outcome["parked"]
    state[VX] = 1.0
    sim.reset(options={"state": state})
    assert not sim.step([0.0, 0.0, 0.0]).outcome["parked"]  # still rolling
    state[VX], state[YAW] = 0.0, 0.3
    sim.reset(options={"state": state})
    assert not sim.step([0.0, 0.0, 0.0]).outcome["parked"]  # crooked


@pytest.mark.parametrize("k", range(8))
def test_scripted_manoeuvre_parks_from_every_candidate(sim: Simulation, k: int) -> None:
    info = sim.reset(options={"start": "candidate", "index": k})
    script = ParkingManeuver(sim.task.spot, sim.task.params)
    rows = []
    while not info.done:
        s = info.state
        rows.append((info.t, s[0], s[1], s[2], s[3], s[4]))
        info = sim.step(script(s))
    s = info.state
    rows.append((info.t, s[0], s[1], s[2], s[3], s[4]))
    assert info.outcome["parked"], info.outcome
    assert info.collisions == 0
    assert 0 < info.outcome["parking_time"] < 20
    arr = np.array(rows).T
    assert metrics.parking_success(*arr, task=sim.task)
    assert metrics.parking_time(*arr, task=sim.task) == pytest.approx(info.outcome["parking_time"])


def test_the_approach_phase_ends_beside_the_gap(sim: Simulation) -> None:
    start = sim.task.start_states("in_distribution", 1)[0]
    start[YAW] = 0.0
    info = sim.reset(options={"state": start})
    assert info.outcome["phase"] == "approach"
    for _ in range(60 * 30):  # drive along the lane, then stop beside the gap
        if info.state[X] >= 5.0:
            break
        info = sim.step([0.0, 0.3, 0.0])
    assert info.outcome["phase"] == "approach"
    for _ in range(300):
        info = sim.step([0.0, 0.0, 1.0 if info.state[VX] > 0 else 0.0])
    assert info.outcome["phase"] == "parking"
    assert info.collisions == 0
