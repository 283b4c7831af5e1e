"""Bit-identical replays, exact snapshots, and rollouts that leave the live simulation alone."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim import make_task
from server.sim.simulation import Simulation


@pytest.fixture(scope="module")
def sims() -> tuple[Simulation, Simulation]:
    task = make_task("racing")
    a, b = Simulation(task, seed=3), Simulation(task, seed=3)
    yield a, b
    a.close()
    b.close()


def controls(n: int, seed: int = 0) -> np.ndarray:
    """Random but driveable controls: throttle-heavy with wandering steer (hits barriers)."""
    rng = np.random.default_rng(seed)
    steer = np.cumsum(rng.normal(0, 0.05, n)).clip(-1, 1)
    return np.column_stack((steer, rng.uniform(0.3, 1.0, n), rng.uniform(0, 0.2, n)))


def trajectory(sim: Simulation, us: np.ndarray) -> tuple[np.ndarray, list[int]]:
    sim.reset(seed=3)
    states, coll = [], []
    for u in us:
        info = sim.step(u)
        states.append(info.state)
        coll.append(info.collisions)
    return np.array(states), coll


def test_same_seed_and_controls_give_bit_identical_trajectories(sims) -> None:
    us = controls(1500)
    a, ca = trajectory(sims[0], us)
    b, cb = trajectory(sims[1], us)
    assert ca[-1] > 0  # the replay includes barrier contacts, the hard part
    assert np.array_equal(a, b)
    assert ca == cb


def test_snapshot_restore_returns_exactly_the_same_future(sims) -> None:
    sim = sims[0]
    us = controls(1200, seed=5)
    sim.reset(seed=3)
    for u in us[:60]:
        sim.step(u)
    snap = sim.snapshot()
    first = [sim.step(u) for u in us[60:]]
    sim.restore(snap)
    second = [sim.step(u) for u in us[60:]]
    assert np.array_equal([i.state for i in first], [i.state for i in second])
    assert [i.collisions for i in first] == [i.collisions for i in second]
    assert [i.outcome for i in first] == [i.outcome for i in second]
    assert first[-1].collisions > snap.collisions  # the future had contacts to reproduce


def test_rollout_matches_the_live_sim_and_does_not_touch_it(sims) -> None:
    sim = sims[0]
    sim.reset(seed=3, options={"s": 100.0, "speed": 30.0})
    before = sim.snapshot()
    us = np.tile([0.0, 0.5, 0.0], (60, 1))
    roll = sim.rollout_open_loop(np.stack([us, us]))
    after = sim.snapshot()
    assert np.array_equal(before.state, after.state) and before.tick == after.tick
    live = [sim.step(u).state for u in us]
    assert np.array_equal(roll.states[0, 1:], np.array(live))
    assert not roll.collided.any()
    closed = sim.rollout(lambda S, k: np.tile([0.0, 0.5, 0.0], (len(S), 1)), 10, 3)
    assert closed.states.shape == (3, 11, 7) and closed.controls.shape == (3, 10, 3)


def test_rollout_flags_collisions_and_holds_the_candidate(sims) -> None:
    sim = sims[0]
    sim.reset(seed=3, options={"s": 100.0, "speed": 30.0})
    straight = np.tile([0.0, 0.5, 0.0], (90, 1))
    left = np.tile([1.0, 0.5, 0.0], (90, 1))
    roll = sim.rollout_open_loop(np.stack([straight, left]))
    assert not roll.collided[0].any()
    assert roll.collided[1, -1] and not roll.collided[1, 0]
    k = int(np.argmax(roll.collided[1]))
    assert roll.collided[1, k:].all()
    assert np.array_equal(roll.states[1, k + 1, :2], roll.states[1, -1, :2])


def test_bad_input_gets_a_clear_error(sims) -> None:
    sim = sims[0]
    with pytest.raises(ValueError, match="unknown racing reset options"):
        sim.reset(options={"speedd": 3})
    sim.reset()
    with pytest.raises(ValueError, match="steer, throttle, brake"):
        sim.step([0.0, 1.0])
    with pytest.raises(ValueError, match="unknown task"):
        make_task("drifting")
    info = sim.step([np.nan, 2.0, -1.0])  # clamped: no steer, full throttle, no brake
    assert info.state[3] > 0
    with pytest.raises(ValueError, match="read-only"):
        info.state[0] = 1.0
