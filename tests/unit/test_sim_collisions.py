"""Collisions: no tunnelling at 50 m/s, one onset per contact, a plausible response, and the
rollouts' geometric check agreeing with pybullet."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim import make_task
from server.sim.racing import RUNOFF
from server.sim.simulation import Simulation
from server.sim.vehicle import VX, VY, YAW, X, Y


@pytest.fixture(scope="module")
def racing() -> Simulation:
    sim = Simulation(make_task("racing"))
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def parking() -> Simulation:
    sim = Simulation(make_task("parking"))
    yield sim
    sim.close()


def head_on(sim: Simulation, s: float, speed: float, side: float = 1.0) -> np.ndarray:
    """A state on the centreline at arc length s, heading straight at the left (side=+1) or
    right (-1) barrier."""
    task = sim.task
    x, y, yaw = task.pose_at(s)
    state = np.zeros(7)
    state[X], state[Y], state[YAW], state[VX] = x, y, yaw + side * np.pi / 2, speed
    return state


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_no_tunnelling_head_on_into_a_barrier_at_50_m_s(racing: Simulation, side: float) -> None:
    tr = racing.task.track
    racing.reset(options={"state": head_on(racing, 200.0, 50.0, side)})
    for _ in range(120):
        info = racing.step([0.0, 1.0, 0.0])
        idx, d = tr.project(info.state[:2])
        assert side * d < tr.w_left[idx] + RUNOFF + 0.05  # centre never beyond the wall face
    assert info.collisions >= 1
    assert np.hypot(info.state[VX], info.state[VY]) < 20.0  # speed lost


def test_a_long_contact_counts_one_collision_onset(racing: Simulation) -> None:
    racing.reset(options={"state": head_on(racing, 200.0, 3.0)})
    contact_ticks = 0
    for _ in range(240):  # keep pushing into the wall for 4 s
        info = racing.step([0.0, 0.4, 0.0])
        contact_ticks += info.in_contact
    assert contact_ticks > 100
    assert info.collisions == 1


def test_sliding_along_a_wall_at_speed_is_one_collision(racing: Simulation) -> None:
    x, y, yaw = racing.task.pose_at(100.0, 6.0 + RUNOFF - 1.5)
    state = np.zeros(7)
    state[X], state[Y], state[YAW], state[VX] = x, y, yaw + 0.12, 40.0
    racing.reset(options={"state": state})
    for _ in range(60):
        info = racing.step([0.1, 0.5, 0.0])
    assert info.collisions == 1


def test_driving_into_a_parked_car_is_one_collision(parking: Simulation) -> None:
    state = np.zeros(7)
    state[X], state[Y], state[VX] = -2.0, 1.2, 4.0  # in the gap, heading for the front car
    parking.reset(options={"state": state})
    for _ in range(180):
        info = parking.step([0.0, 0.3, 0.0])
    assert info.collisions == 1
    assert info.state[X] + 2.25 < 6.5 + 0.06  # pushed back out of the parked car


@pytest.mark.parametrize("task_name", ["racing", "parking"])
def test_rollout_check_agrees_with_pybullet(
    task_name: str, racing: Simulation, parking: Simulation
) -> None:
    sim = racing if task_name == "racing" else parking
    rng = np.random.default_rng(7)
    if task_name == "racing":
        tr = sim.task.track
        idx = rng.integers(0, tr.n, 400)
        d = rng.uniform(-(6 + RUNOFF), 6 + RUNOFF, 400)  # centre on the road side of the walls
        xy = tr.centerline[idx] + tr.normal_left[idx] * d[:, None]
        yaw = tr.heading[idx] + rng.normal(0, 0.6, 400)
    else:
        xy = np.column_stack((rng.uniform(-14, 14, 400), rng.uniform(0.5, 4.0, 400)))
        xy = xy[(np.abs(xy[:, 0]) < 6.5) | (xy[:, 1] > 2.1)]  # centres outside parked cars
        yaw = rng.normal(0, 0.5, 400)
    agree = disagree = 0
    for k in range(len(xy)):
        state = np.zeros(7)
        state[X], state[Y], state[YAW] = xy[k, 0], xy[k, 1], yaw[k]
        sim.reset(options={"state": state})
        check = sim.task.rollout_checker(state, sim.progress, 1)
        flag = np.zeros(1, dtype=bool)
        check(state[None, :], flag)
        contacts = sim.world.contacts(state[X], state[Y], state[YAW])
        depth = max((c.depth for c in contacts), default=-1.0)
        if abs(depth) < 0.15:  # within 15 cm of touching: chords vs arcs may differ
            continue
        agree += int(flag[0] == (depth > 0))
        disagree += int(flag[0] != (depth > 0))
    assert agree > 100
    assert disagree == 0
