"""Trial metrics: the one implementation used by the server at trial end and by analysis.

Pure functions of a trial's sample arrays (one row per tick): t [s], x, y [m], yaw [rad], vx, vy
[m/s], steer, throttle, brake, collision / in-contact flags. Lap time and parking outcomes replay
the task's own progress logic (`RacingTask.update`, `ParkingTask.update`) over the positions, so
they agree with what the live simulation reported.

Definitions
- collisions: the number of collision onsets = rising edges of the per-tick contact flags (a
  contact that lasts many ticks counts once).
- lap time: time between the first two valid crossings of the start line (every checkpoint
  passed in order in between), crossing times interpolated within the tick [s]; None if no lap.
- DTW to the nearest expert: both paths are reduced to (x, y) points resampled every
  DTW_SPACING = 2 m of arc length (so the distance measures the line driven, not the speed);
  then dtaidistance's `dtw_ndim.distance_fast`, whose value is sqrt(sum of squared Euclidean
  point distances along the optimal warping path) [m]; the minimum over the experts.
- control jerk = mean |d^2u/dt^2| [1/s^2]: each control channel u (steer in [-1, 1], throttle,
  brake in [0, 1]; dimensionless) is smoothed by a centred moving average over JERK_SMOOTH =
  0.1 s, then differentiated twice by finite differences in time; the metric is the time-mean
  of |d^2u/dt^2| summed over the three channels, in 1/s^2 (see `control_jerk` for why the
  second derivative).
- parking time: time from the start of the parking phase to the first tick parked [s]; None if
  the car never parked. Parking success: parked at any tick (in the spot, within tolerances,
  stopped)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

DTW_SPACING = 2.0  # [m]
JERK_SMOOTH = 0.1  # [s]


def _arr(a: Any, name: str) -> np.ndarray:
    out = np.asarray(a, dtype=float).reshape(-1)
    if out.size and not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return out


def _same_length(**arrays: np.ndarray) -> int:
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"sample arrays differ in length: {lengths}")
    return next(iter(lengths.values()))


def collisions(flags: Sequence[bool] | np.ndarray) -> int:
    """Collision onsets: rising edges of per-tick contact (or onset) flags."""
    f = np.asarray(flags, dtype=bool).reshape(-1)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def _replay(
    task: Any,
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    extra: dict[str, np.ndarray] | None = None,
) -> list[dict[str, Any]]:
    """Run the task's progress update over recorded positions; one outcome per sample."""
    from server.sim.vehicle import STATE_DIM, VX, VY, YAW

    n = len(t)
    if n == 0:
        return []
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0 / 60.0
    if not dt > 0:
        raise ValueError("sample times must increase")
    states = np.zeros((n, STATE_DIM))
    states[:, 0], states[:, 1] = x, y
    for key, col in (("yaw", YAW), ("vx", VX), ("vy", VY)):
        if extra and key in extra:
            states[:, col] = extra[key]
    rng = np.random.default_rng(0)
    _, progress = task.initial_state(rng, {"state": states[0]})
    outs = []
    t0 = t[0]
    for i in range(n):
        tick = int(round((t[i] - t0) / dt))
        out, _ = task.update(progress, states[max(i - 1, 0)], states[i], tick, dt)
        outs.append(out)
    return outs


def lap_time(t: Any, x: Any, y: Any, task: Any = None) -> float | None:
    """The first completed lap's time [s] (see module doc), or None."""
    from server.sim.racing import RacingTask

    t, x, y = _arr(t, "t"), _arr(x, "x"), _arr(y, "y")
    _same_length(t=t, x=x, y=y)
    task = task or RacingTask()
    for out in _replay(task, t, x, y):
        if out["lap_times"]:
            return float(out["lap_times"][0]) + 0.0
    return None


def resample_path(x: Any, y: Any, spacing: float = DTW_SPACING) -> np.ndarray:
    """(M, 2) points every `spacing` metres of arc length along the polyline (x, y)."""
    xy = np.column_stack((_arr(x, "x"), _arr(y, "y")))
    if len(xy) == 0:
        raise ValueError("empty path")
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-9]
    xy = xy[keep]
    if len(xy) < 2:
        return xy.copy()
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    q = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.column_stack((np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])))


def dtw_to_experts(
    x: Any, y: Any, experts: Sequence[np.ndarray], spacing: float = DTW_SPACING
) -> tuple[float, int]:
    """(DTW distance [m] to the nearest expert, that expert's index); experts are arrays whose
    columns 1, 2 are x, y (the stored layout) or (N, 2) arrays of x, y."""
    from dtaidistance import dtw_ndim

    if len(experts) == 0:
        raise ValueError("no expert trajectories")
    trial = resample_path(x, y, spacing)
    best, best_k = np.inf, -1
    for k, e in enumerate(experts):
        e = np.asarray(e, dtype=float)
        ex, ey = (e[:, 0], e[:, 1]) if e.shape[1] == 2 else (e[:, 1], e[:, 2])
        d = float(
            dtw_ndim.distance_fast(
                np.ascontiguousarray(trial), np.ascontiguousarray(resample_path(ex, ey, spacing))
            )
        )
        if d < best:
            best, best_k = d, k
    return best, best_k


def control_jerk(
    t: Any, steer: Any, throttle: Any, brake: Any, smooth: float = JERK_SMOOTH
) -> float:
    """Control jerk = mean |d^2u/dt^2| [1/s^2]: the time-mean of the absolute second time
    derivative of each control channel u (smoothed over `smooth` seconds), summed over steer,
    throttle and brake. The controls are dimensionless, so the unit is 1/s^2.

    Why the second derivative. The paper measures racing "smoothness (measured as jerk action
    input)" (Section 5.1.1) without giving the order. Treating a pedal or steering position u as
    the input's "position", du/dt is the input rate and d^2u/dt^2 the derivative of the input
    rate (the input's acceleration); that is what this metric is. It is not d^3u/dt^3, the
    literal third derivative of the input. We keep d^2u/dt^2 because (1) unsmooth driving
    input is an abrupt change of the input rate (a stab at a pedal, sawing at the wheel):
    d^2u/dt^2 scores a steady ramp of the input zero and grows with such changes; (2) every
    further finite difference at 60 Hz amplifies tick-level input noise (keyboard and gamepad
    steps) by up to 2/dt = 120 more, so a third difference would weigh that noise far more than
    the driver's corrections; (3) it is the definition documented in docs/architecture.md and
    behind every recorded value, so earlier studies stay comparable. Note that the vehicle's
    own jerk (d^3 of its position) is roughly proportional to du/dt, since throttle and brake
    set a force and steering sets a curvature."""
    t = _arr(t, "t")
    chans = [_arr(steer, "steer"), _arr(throttle, "throttle"), _arr(brake, "brake")]
    _same_length(t=t, steer=chans[0], throttle=chans[1], brake=chans[2])
    if len(t) < 3:
        return 0.0
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ValueError("sample times must increase")
    grid = t[0] + np.arange(int(round((t[-1] - t[0]) / dt)) + 1) * dt  # uniform tick grid
    width = max(int(round(smooth / dt)), 1)
    kernel = np.ones(width) / width
    total = 0.0
    for u in chans:
        ug = np.interp(grid, t, u)
        pad = np.r_[np.full(width // 2, ug[0]), ug, np.full(width - 1 - width // 2, ug[-1])]
        us = np.convolve(pad, kernel, mode="valid")
        total += float(np.mean(np.abs(np.diff(us, n=2)))) / dt**2
    return total


def _parking_outcomes(
    t: Any, x: Any, y: Any, yaw: Any, vx: Any, vy: Any, task: Any
) -> list[dict[str, Any]]:
    from server.sim.parking import ParkingTask

    t, x, y = _arr(t, "t"), _arr(x, "x"), _arr(y, "y")
    extra = {"yaw": _arr(yaw, "yaw"), "vx": _arr(vx, "vx"), "vy": _arr(vy, "vy")}
    _same_length(t=t, x=x, y=y, **extra)
    return _replay(task or ParkingTask(), t, x, y, extra)


def parking_time(
    t: Any, x: Any, y: Any, yaw: Any, vx: Any, vy: Any, task: Any = None
) -> float | None:
    """Time from the parking phase's start to the first tick parked [s], or None."""
    for out in _parking_outcomes(t, x, y, yaw, vx, vy, task):
        if out["parked"]:
            return float(out["parking_time"])
    return None


def parking_success(t: Any, x: Any, y: Any, yaw: Any, vx: Any, vy: Any, task: Any = None) -> bool:
    """Parked (in the spot within tolerances, stopped) at any tick of the parking phase."""
    return parking_time(t, x, y, yaw, vx, vy, task) is not None
