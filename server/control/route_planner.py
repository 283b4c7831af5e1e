"""Route planner: waypoints from the car onto an expert trajectory and along it to a goal point.

It plays the part of CARLA's Global Route Planner in the paper (Section 5.1): the route joins the
car's current position smoothly (a cosine fade of its lateral offset over `join_m`) onto the
expert line, follows that line to the goal and continues past it (so a controller looking ahead
near the goal still has a path). Waypoints are resampled every `spacing` metres and carry the
expert's speed, which the PID follows."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Route:
    points: np.ndarray  # (M, 3): x, y, reference speed; uniformly `spacing` apart
    goal_index: int  # index in `points` of the goal
    length_to_goal: float  # arc length from the car to the goal [m]
    spacing: float


def is_closed(line: np.ndarray) -> bool:
    seg = np.hypot(*np.diff(line[:, :2], axis=0).T)
    return bool(np.hypot(*(line[0, :2] - line[-1, :2])) < 3.0 * max(np.median(seg), 1e-6))


def nearest_index(line: np.ndarray, xy: np.ndarray) -> int:
    return int(np.argmin(((line[:, :2] - np.asarray(xy)[:2]) ** 2).sum(1)))


def resample(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, k) resampled every `spacing` m of arc length; also the arc length of each
    input point."""
    seg = np.hypot(*np.diff(points[:, :2], axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.arange(0.0, s[-1] + 1e-9, spacing)
    out = np.stack([np.interp(grid, s, points[:, k]) for k in range(points.shape[1])], axis=1)
    return out, s


def plan_route(
    car_xy: np.ndarray,
    line: np.ndarray,
    goal_index: int,
    start_index: int | None = None,
    beyond_m: float = 120.0,
    join_m: float = 25.0,
    spacing: float = 1.0,
    closed: bool | None = None,
    uniform: bool = False,
    rejoin_m: float = 0.0,
) -> Route:
    """Waypoints from `car_xy` along `line` (N, >= 3: x, y, speed) to `line[goal_index]`.

    A closed line (a lap) wraps around; an open one stops at its end. `closed` = None guesses
    from the gap between the line's ends. `uniform`: the line is already resampled every
    `spacing` m (`resample`), so the route is a slice of it (fast enough for every decision).
    `rejoin_m`: a car closer than this to the line gets no joining curve (replanning would
    otherwise forgive the controller its tracking error)."""
    line = np.asarray(line, dtype=float)
    if line.ndim != 2 or line.shape[1] < 3 or len(line) < 2:
        raise ValueError("line must be (N, >= 3): x, y, speed")
    n = len(line)
    closed = is_closed(line) if closed is None else closed
    i0 = nearest_index(line, car_xy) if start_index is None else int(start_index)
    gi = int(goal_index)
    if closed:
        ahead = (gi - i0) % n
        step = spacing if uniform else np.median(np.hypot(*np.diff(line[:, :2], axis=0).T))
        extra = int(np.ceil(beyond_m / max(step, 1e-3)))
        idx = (i0 + np.arange(ahead + extra + 1)) % n
    else:
        if gi < i0:
            gi = i0
        ahead = gi - i0
        idx = np.arange(i0, n)
    pts = line[idx, :3].copy()
    # fade the car's offset from the line out over join_m: a smooth joining curve
    offset = np.asarray(car_xy, float)[:2] - pts[0, :2]
    if np.hypot(*offset) < rejoin_m:  # near the line: follow it, let the controller correct
        offset = np.zeros(2)
    seg = np.hypot(*np.diff(pts[:, :2], axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    w = 0.5 * (1.0 + np.cos(np.pi * np.clip(s / join_m, 0.0, 1.0)))
    pts[:, :2] += w[:, None] * offset
    if uniform:  # already `spacing` apart: the fade moves points by far less than that
        seg2 = np.hypot(*np.diff(pts[: ahead + 1, :2], axis=0).T)
        return Route(pts, ahead, float(seg2.sum()), spacing)
    out, s2 = resample(pts, spacing)
    length = float(s2[ahead])
    return Route(out, int(round(length / spacing)), length, spacing)


def clamp_to_corridor(line: np.ndarray, track: Any, margin: float) -> np.ndarray:
    """The line (N, >= 2) with every point pulled back inside the track edges less `margin`,
    as a road-graph planner keeps its waypoints on the lanes. `track` is a `server.sim.track.
    Track` (centreline, normals, widths, `project`)."""
    out = np.asarray(line, dtype=float).copy()
    idx, d = track.project(out[:, :2])
    lo = -track.w_right[idx] + margin
    hi = track.w_left[idx] - margin
    dc = np.clip(d, lo, hi)
    out[:, :2] += (dc - d)[:, None] * track.normal_left[idx]
    return out
