"""The experts on the real simulation: racing laps without collisions, parking from in- and
out-of-distribution starts without collisions; the NMPC process never makes the tick wait."""

from __future__ import annotations

import numpy as np
import pytest

from server.assist.params import AssistParams
from server.control.nmpc_process import NMPCProcess
from server.control.parking_expert import ParkingExpert, scene_of
from server.control.pure_pursuit import pure_pursuit_steer
from server.control.racing_expert import RacingExpert
from server.control.route_planner import plan_route
from server.sim.parking import ParkingTask
from server.sim.racing import RacingTask
from server.sim.simulation import Simulation
from server.sim.vehicle import DEFAULT_PARAMS, make_state


def test_pure_pursuit_steers_towards_the_target() -> None:
    s = make_state(0, 0, 0, 10.0)
    assert pure_pursuit_steer(s, np.array([20.0, 0.0])) == pytest.approx(0.0, abs=1e-9)
    assert pure_pursuit_steer(s, np.array([20.0, 5.0])) > 0  # left is positive
    assert pure_pursuit_steer(s, np.array([20.0, -5.0])) < 0


def test_route_planner_joins_the_line_and_measures_the_route() -> None:
    line = np.column_stack([np.arange(0, 200.0), np.zeros(200), np.full(200, 30.0)])
    r = plan_route(np.array([10.0, 3.0]), line, goal_index=110, closed=False)
    assert r.points[0, 1] == pytest.approx(3.0, abs=1e-6)  # starts at the car
    assert abs(r.points[40, 1]) < 1e-6  # on the line after the join
    assert r.length_to_goal == pytest.approx(100.0, abs=0.5)
    assert np.allclose(r.points[:, 2], 30.0)


@pytest.mark.parametrize("line", [0, 3])
def test_racing_expert_laps_without_collisions(line: int) -> None:
    task = RacingTask()
    sim = Simulation(task, seed=0)
    expert = RacingExpert(AssistParams(), line=line)
    info = sim.reset()
    expert.reset(sim)
    while not info.done:
        info = sim.step(expert.control(sim))
    assert info.outcome["laps"] == 1
    assert info.collisions == 0
    recorded = float(task.expert_trajectories[line][-1, 0])
    assert info.outcome["lap_time"] < 1.2 * recorded


# one start of each kind here; `python scripts/evaluate_experts.py parking` runs all 16
@pytest.mark.parametrize("kind,k", [("in_distribution", 3), ("out_of_distribution", 5)])
def test_parking_expert_parks_without_collision(kind: str, k: int) -> None:
    task = ParkingTask()
    sim = Simulation(task, seed=0)
    expert = ParkingExpert(AssistParams(nmpc_sync=True))
    start = task.start_states(kind, 8)[k]
    info = sim.reset(options={"state": start})
    expert.reset(sim)
    while not info.done:
        info = sim.step(expert.control(sim))
    expert.close()
    assert info.outcome["parked"], info.outcome
    assert info.collisions == 0


def test_nmpc_process_drops_requests_while_it_solves() -> None:
    worker = NMPCProcess(scene_of(ParkingTask()), horizon=40, dt=0.25, params=DEFAULT_PARAMS)
    try:
        x0 = np.array([8.5, 3.5, 0.0, 0.0])
        worker.wait_idle()  # the problem is built in the solver's process
        assert worker.submit(x0, 0.0, 0.0)
        assert not worker.submit(x0, 0.0, 0.0)  # busy: dropped, the caller goes on at once
        worker.wait_idle()
        plan = worker.latest()
        assert plan is not None and plan.ok and plan.t0 == 0.0
        assert worker.solve_ms and worker.submit(x0, 0.0, 0.1)
        worker.reset()  # a new trial while that solve runs: its plan must not be followed
        assert worker.latest() is None
        worker.wait_idle()
        assert worker.latest() is None and len(worker.solve_ms) == 2
        assert worker.submit(x0, 0.0, 0.0)
        worker.wait_idle()
        assert worker.latest() is not None
    finally:
        worker.close()
    assert worker._proc.returncode == 0


def test_nmpc_process_exits_when_its_parent_end_closes() -> None:
    worker = NMPCProcess(scene_of(ParkingTask()), horizon=40, dt=0.25, params=DEFAULT_PARAMS)
    worker._conn.close()  # as when the host process is killed
    assert worker._proc.wait(timeout=30) == 0
