"""The racing expert (Section 5.1): a PID speed controller and a pure-pursuit steering controller
following the waypoints of a route planned towards a goal on an expert trajectory.

`RouteFollower` runs B routes at once, so the same code drives the live car (B = 1) and the B
candidates of a PSN beam rollout."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from server.control.pid import PID, pedals
from server.control.pure_pursuit import pure_pursuit_steer
from server.control.route_planner import Route
from server.sim.vehicle import DEFAULT_PARAMS, G, VX, VY, X, Y, VehicleParams

SEARCH_WINDOW = 40  # waypoints searched ahead of the last match each tick (1 m apart)
BRAKE_PREVIEW = 120  # waypoints over which the braking envelope is taken
BRAKE_G = 0.85  # deceleration the expert plans with, as a fraction of mu * g


class RouteFollower:
    """Pure pursuit + PID along B routes. Call with states (B, 7); returns controls (B, 3)."""

    def __init__(self, routes: Sequence[Route], dt: float, lookahead_m: float = 8.0,
                 lookahead_s: float = 0.35, speed_scale: float = 1.0,
                 params: VehicleParams = DEFAULT_PARAMS) -> None:
        if not routes:
            raise ValueError("RouteFollower needs at least one route")
        m = max(len(r.points) for r in routes)
        pad = SEARCH_WINDOW + BRAKE_PREVIEW + 64
        self.pts = np.empty((len(routes), m + pad, 3))
        for b, r in enumerate(routes):
            n = len(r.points)
            self.pts[b, :n] = r.points
            self.pts[b, n:] = r.points[-1]  # hold the end: the car stops there
        self.spacing = routes[0].spacing
        self.idx = np.zeros(len(routes), dtype=int)
        self.dt, self.params = dt, params
        self.lookahead_m, self.lookahead_s, self.speed_scale = lookahead_m, lookahead_s, speed_scale
        self.pid = PID()
        self.pid.reset(len(routes))
        self._rows = np.arange(len(routes))
        self._win = np.arange(SEARCH_WINDOW)
        self._prev = np.arange(BRAKE_PREVIEW)
        self._a_brake = BRAKE_G * params.mu * G

    def progress(self) -> np.ndarray:
        """Index of the waypoint each car has reached."""
        return self.idx.copy()

    def __call__(self, states: np.ndarray, k: int = 0) -> np.ndarray:
        s = np.atleast_2d(states)
        rows = self._rows[: len(s)]
        win = np.minimum(self.idx[:, None] + self._win, self.pts.shape[1] - 1)
        cand = self.pts[rows[:, None], win, :2]
        d2 = ((cand - s[:, None, :2]) ** 2).sum(-1)
        self.idx = win[rows, np.argmin(d2, axis=1)]
        v = np.hypot(s[:, VX], s[:, VY])
        ld = self.lookahead_m + self.lookahead_s * v
        ti = np.minimum(self.idx + np.ceil(ld / self.spacing).astype(int), self.pts.shape[1] - 1)
        target = self.pts[rows, ti, :2]
        steer = pure_pursuit_steer(s, target, self.params)
        # braking envelope: the fastest speed now from which every later reference is reachable
        pj = np.minimum(self.idx[:, None] + self._prev, self.pts.shape[1] - 1)
        vj = self.pts[rows[:, None], pj, 2] * self.speed_scale
        dist = self._prev * self.spacing
        v_ref = np.sqrt(vj**2 + 2.0 * self._a_brake * dist).min(axis=1)
        throttle, brake = pedals(self.pid(v_ref - v, self.dt))
        return np.stack([steer, throttle, brake], axis=1)

    def target(self) -> np.ndarray:
        return self.pts[self._rows, self.idx, :2]


def positions(states: np.ndarray) -> np.ndarray:
    return np.atleast_2d(states)[:, [X, Y]]
