"""Trial metrics: collisions as onsets, DTW, jerk, lap time, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim import metrics


def test_collisions_count_rising_edges() -> None:
    assert metrics.collisions([0, 1, 1, 1, 0, 0, 1, 0, 1]) == 3
    assert metrics.collisions([1, 1, 0]) == 1
    assert metrics.collisions([]) == 0


def test_dtw_is_zero_for_the_same_line_at_any_sampling_and_grows_with_offset() -> None:
    s = np.linspace(0, 500, 2000)
    x, y = s, 20 * np.sin(s / 50)
    expert = np.column_stack((x[::7], y[::7]))  # same line, sampled differently
    d_same, _ = metrics.dtw_to_experts(x, y, [expert])
    d_off, _ = metrics.dtw_to_experts(x, y + 1.0, [expert])
    d_far, k = metrics.dtw_to_experts(x, y + 3.0, [expert + [0, 10.0], expert])
    assert d_same < 0.2 * d_off  # chords of the coarser sampling only
    assert d_off == pytest.approx(np.sqrt(len(metrics.resample_path(x, y))) * 1.0, rel=0.1)
    assert k == 1 and d_far > d_off


def test_control_jerk_definition() -> None:
    t = np.arange(0, 10, 1 / 60)
    zero = np.zeros_like(t)
    assert metrics.control_jerk(t, zero, zero + 0.5, zero) == pytest.approx(0.0, abs=1e-9)
    ramp = np.clip(t / 10, 0, 1)
    assert metrics.control_jerk(t, ramp, zero, zero) < 0.05  # only the ends bend
    w = 2 * np.pi  # sin(w t): |d2u/dt2| averages 2 w^2 / pi
    j = metrics.control_jerk(t, 0.5 * np.sin(w * t), zero, zero)
    assert j == pytest.approx(0.5 * 2 * w * w / np.pi, rel=0.1)
    with pytest.raises(ValueError, match="differ in length"):
        metrics.control_jerk(t, zero[:-1], zero, zero)


def test_control_jerk_is_the_second_derivative_of_a_cubic_by_hand() -> None:
    # u = 3 s^2 - 2 s^3, s = t / T (a cubic from 0 to 1, flat at both ends, so the padding at
    # the ends adds nothing): d^2u/dt^2 = (6 - 12 s) / T^2, whose |.| averages 3 / T^2 over the
    # trial; a moving average leaves a cubic's second derivative unchanged. A d^3 definition
    # would give 12 / T^3 instead, and d^1 1 / T: the unit is 1/s^2.
    T = 10.0
    t = np.arange(0, T + 1e-9, 1 / 60)
    s = t / T
    u = 3 * s**2 - 2 * s**3
    zero = np.zeros_like(t)
    assert metrics.control_jerk(t, zero, u, zero) == pytest.approx(3 / T**2, rel=0.01)
    # summed over the three channels (the sign of a channel does not matter)
    assert metrics.control_jerk(t, -u, u, 1 - u) == pytest.approx(9 / T**2, rel=0.01)
    # twice as fast: four times the jerk (1/s^2)
    t2 = t / 2
    assert metrics.control_jerk(t2, zero, u, zero) == pytest.approx(4 * 3 / T**2, rel=0.02)


def test_bad_samples_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="NaN"):
        metrics.lap_time([0, 1], [0, np.nan], [0, 0])
    with pytest.raises(ValueError, match="no expert"):
        metrics.dtw_to_experts([0, 1], [0, 1], [])
