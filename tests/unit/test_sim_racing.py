"""Racing: laps need every checkpoint in order, off-track detection, CSV tracks, experts, and a
scripted perfect-information driver that completes a clean lap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.sim import make_task, metrics
from server.sim.driver import PathFollower
from server.sim.raceline import speed_profile
from server.sim.racing import TIME_LIMIT, RacingTask
from server.sim.simulation import Simulation
from server.sim.vehicle import YAW, X, Y


@pytest.fixture(scope="module")
def task() -> RacingTask:
    return make_task("racing")


def replay(task: RacingTask, xy: np.ndarray, dt: float = 1 / 60) -> dict:
    state = np.zeros(7)
    state[:2] = xy[0]
    _, pr = task.initial_state(np.random.default_rng(0), {"state": state})
    out: dict = {}
    prev = state
    for k, p in enumerate(xy):
        s = np.zeros(7)
        s[:2] = p
        out, _ = task.update(pr, prev, s, k, dt)
        prev = s
    return out


def densify(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    out = [points[0]]
    for a, b in zip(points[:-1], points[1:], strict=True):
        n = max(int(np.linalg.norm(b - a) / step), 1)
        out.extend(a + (b - a) * (i / n) for i in range(1, n + 1))
    return np.array(out)


def test_the_circuit_is_about_3_km_and_12_m_wide(task: RacingTask) -> None:
    tr = task.track
    assert 2800 < tr.length < 3400
    assert np.allclose(tr.w_left + tr.w_right, 12.0)
    radius = 1 / np.abs(tr.curvature)
    assert radius.min() < 40  # a tight turn...
    end = tr.s > 0.85 * tr.length  # ...near the end, after a long straight
    assert radius[end].min() < 40


def test_following_the_centreline_counts_a_lap(task: RacingTask) -> None:
    tr = task.track
    start = tr.length - 8.0
    path = np.vstack([tr.centerline[int(start / tr.ds) :], tr.centerline, tr.centerline[:10]])
    out = replay(task, path)
    assert out["laps"] == 1


def test_a_shortcut_across_the_infield_does_not_count(task: RacingTask) -> None:
    tr = task.track
    i0 = int((tr.length - 8.0) / tr.ds)
    i_far = int(1200 / tr.ds)
    # drive from the start to 1.2 km, then straight across the infield back to the line
    path = np.vstack([tr.centerline[i0:], tr.centerline[:i_far]])
    cut = densify(np.array([tr.centerline[i_far], tr.centerline[i0 - 40]]))
    again = tr.centerline[i0 - 40 :]
    out = replay(task, np.vstack([path, cut, again, tr.centerline[:20]]))
    assert out["started"]
    assert out["laps"] == 0
    assert out["lap_time"] is None


def test_driving_backwards_over_the_line_does_not_count(task: RacingTask) -> None:
    tr = task.track
    path = np.vstack([tr.centerline[:50][::-1], tr.centerline[-200:][::-1]])
    assert replay(task, path)["started"] is False


def test_off_track_is_detected(task: RacingTask) -> None:
    sim = Simulation(task)
    x, y, yaw = task.pose_at(300.0, 6.8)  # on the run-off, before the barrier
    state = np.zeros(7)
    state[X], state[Y], state[YAW] = x, y, yaw
    assert sim.reset(options={"state": state}).outcome["off_track"]
    x, y, yaw = task.pose_at(300.0, 5.0)
    state[X], state[Y] = x, y
    assert not sim.reset(options={"state": state}).outcome["off_track"]
    sim.close()


def test_a_racetrack_database_csv_loads(tmp_path: Path) -> None:
    theta = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    rows = np.column_stack(
        (300 * np.cos(theta), 200 * np.sin(theta), np.full(60, 5.0), np.full(60, 7.0))
    )
    path = tmp_path / "oval.csv"
    np.savetxt(path, rows, delimiter=",", header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    task = make_task("racing", track_csv=path)
    assert abs(task.track.length - 1586.5) < 20  # ellipse perimeter
    assert np.allclose(task.track.w_left, 7.0) and np.allclose(task.track.w_right, 5.0)
    sim = Simulation(task)
    info = sim.reset()
    assert not info.outcome["off_track"]
    sim.close()
    bad = tmp_path / "bad.csv"
    bad.write_text("x_m,y_m\n1,2\n")
    with pytest.raises(ValueError, match="racetrack-database"):
        RacingTask.from_csv(bad)


def test_five_distinct_expert_laps_are_stored(task: RacingTask) -> None:
    experts = task.expert_trajectories
    assert len(experts) == 5
    for e in experts:
        assert e.shape[1] == 8
        lap = metrics.lap_time(e[:, 0], e[:, 1], e[:, 2], task)
        assert lap is not None and lap < 100.0
    for i in range(5):
        d, k = metrics.dtw_to_experts(experts[i][:, 1], experts[i][:, 2], experts)
        assert k == i and d == 0.0
        others = [experts[j] for j in range(5) if j != i]
        assert metrics.dtw_to_experts(experts[i][:, 1], experts[i][:, 2], others)[0] > 20.0


def test_scripted_driver_completes_a_lap_without_collisions(task: RacingTask) -> None:
    sim = Simulation(task)
    line = task.track.offset_line(np.zeros(task.track.n))
    driver = PathFollower(line, speed_profile(line, task.params, 0.85), task.params)
    info = sim.reset()
    while not info.done:
        info = sim.step(driver(info.state))
    sim.close()
    assert info.outcome["laps"] == 1
    assert info.collisions == 0
    assert info.outcome["lap_time"] < TIME_LIMIT
    assert 70 < info.outcome["lap_time"] < 110


def test_periodic_spline_is_scipys_periodic_cubic_spline() -> None:
    """The track's spline (numpy alone, so that workers do not load scipy) is the interpolant
    of scipy's CubicSpline(bc_type="periodic"), also between and at the knots, and closes C2."""
    from scipy.interpolate import CubicSpline

    from server.sim.track import PeriodicCubicSpline

    rng = np.random.default_rng(3)
    for n in (3, 7, 120):
        x = np.r_[0.0, np.cumsum(rng.uniform(0.2, 4.0, n))]
        y = rng.normal(size=(n + 1, 4))
        y[-1] = y[0]
        u = np.r_[np.linspace(0.0, x[-1], 3001), x]
        ours, theirs = PeriodicCubicSpline(x, y), CubicSpline(x, y, bc_type="periodic")
        assert np.abs(ours(u) - theirs(u)).max() < 1e-9
        assert np.allclose(ours(x), y)
        eps = 1e-6  # first and second derivatives match across the seam
        d_end = (ours(np.array([x[-1]])) - ours(np.array([x[-1] - eps]))) / eps
        d_start = (ours(np.array([eps])) - ours(np.array([0.0]))) / eps
        assert np.allclose(d_end, d_start, atol=1e-4)
    with pytest.raises(ValueError):
        PeriodicCubicSpline(np.array([0.0, 1.0, 1.0]), np.zeros(3))
