"""Vehicle dynamics: top speed, limit handling, reverse convention, clamping, vectorisation."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim import vehicle
from server.sim.vehicle import STEER, VX, VY, YAW_RATE

P = vehicle.DEFAULT_PARAMS
DT = 1.0 / 60.0


def run(state: np.ndarray, control: list[float], ticks: int) -> np.ndarray:
    u = np.array(control, dtype=float)
    for _ in range(ticks):
        state = vehicle.step(state, u, P, DT)
    return state


def test_full_throttle_passes_45_m_s() -> None:
    s = run(vehicle.make_state(), [0.0, 1.0, 0.0], 60 * 30)
    assert s[VX] > 45.0
    assert P.top_speed() > 45.0


def test_corner_entered_too_fast_understeers_or_spins() -> None:
    """Full lock at 45 m/s: the kinematic yaw rate would be huge; the tyres saturate, the car
    slides (large body slip or yaw rate far below kinematic) and lateral acceleration stays
    bounded by the friction circle."""
    s = vehicle.make_state(vx=45.0)
    lat_acc = []
    for _ in range(90):
        s = vehicle.step(s, np.array([1.0, 0.0, 0.0]), P, DT)
        lat_acc.append(abs(s[VX] * s[YAW_RATE]))
    kinematic_r = s[VX] * np.tan(s[STEER]) / P.wheelbase
    slip = abs(np.arctan2(s[VY], s[VX]))
    assert abs(s[YAW_RATE]) < 0.7 * abs(kinematic_r) or slip > 0.15
    assert np.median(lat_acc) < 1.2 * P.mu_rear * vehicle.G


def test_gentle_corner_follows_the_kinematic_path() -> None:
    s = run(vehicle.make_state(vx=15.0), [0.05, 0.1, 0.0], 180)
    kinematic_r = s[VX] * np.tan(s[STEER]) / P.wheelbase
    assert abs(s[YAW_RATE] - kinematic_r) < 0.2 * abs(kinematic_r)


def test_brake_stops_then_reverses_and_throttle_brakes_a_reversing_car() -> None:
    s = run(vehicle.make_state(vx=3.0), [0.0, 0.0, 1.0], 25)
    assert -0.5 < s[VX] <= 0.0  # stopped (never through zero while braking) then reversing
    s = run(s, [0.0, 0.0, 1.0], 60 * 8)
    assert -P.reverse_top_speed - 1e-6 <= s[VX] < -4.0
    vx = []
    for _ in range(90):  # throttle while reversing brakes to a stop, then drives forward
        s = vehicle.step(s, np.array([0.0, 1.0, 0.0]), P, DT)
        vx.append(s[VX])
    assert np.all(np.diff(vx) >= 0.0)
    assert min(abs(v) for v in vx) <= vehicle.V_GEAR  # came to rest before changing direction
    assert vx[-1] > 0.5


def test_clamp_control_clamps_and_zeroes_nan() -> None:
    u = vehicle.clamp_control([[2.0, -1.0, np.nan], [-3.0, 0.5, 7.0]])
    assert u.tolist() == [[1.0, 0.0, 0.0], [-1.0, 0.5, 1.0]]
    with pytest.raises(ValueError, match="shape"):
        vehicle.clamp_control([1.0, 2.0])


def test_batch_step_equals_row_by_row() -> None:
    rng = np.random.default_rng(1)
    S = np.zeros((6, 7))
    S[:, VX] = rng.uniform(0, 40, 6)
    S[:, 2] = rng.uniform(-3, 3, 6)
    U = vehicle.clamp_control(rng.uniform(-1, 1, (6, 3)))
    batch = vehicle.step(S, U, P, DT)
    rows = np.array([vehicle.step(S[i], U[i], P, DT) for i in range(6)])
    assert np.array_equal(batch, rows)


def test_paper_state_has_world_frame_velocity() -> None:
    s = vehicle.make_state(yaw=np.pi / 2, vx=10.0)
    p10 = vehicle.paper_state(s)
    assert p10.shape == (10,)
    assert np.allclose(p10[6:8], [0.0, 10.0])
