"""The racing expert (Section 5.1): a PID speed controller and a pure-pursuit steering controller
following the waypoints of a route planned towards a goal on an expert trajectory.

`RouteFollower` runs B routes at once, so the same code drives the live car (B = 1) and the B
candidates of a PSN beam rollout."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from server.control.pid import PID
from server.control.route_planner import (
    Route,
    clamp_to_corridor,
    nearest_index,
    plan_route,
    resample,
)
from server.sim.vehicle import DEFAULT_PARAMS, V_GEAR, G, VehicleParams, X, Y

SEARCH_WINDOW = 40  # waypoints searched ahead of the last match each tick (1 m apart)
BRAKE_PREVIEW = 120  # waypoints over which the braking envelope is taken
BRAKE_G = 0.7  # deceleration the expert plans with, as a fraction of mu * g
GRIP = 0.9  # share of the friction circle the expert uses
PEAK_SLIP_SHARE = 0.8  # of the slip angle at the tyre force peak
YAW_DAMPING = 0.08  # s: road-wheel angle per unit yaw-rate error
YAW_DAMPING_OVER = 0.25  # s: the same when the car over-rotates
PEDAL_RATE = 3.0  # 1/s: fastest pedal change
LATERAL_GAIN = 0.02  # rad of road-wheel angle per m off the route
LINE_SPACING = 1.0  # m between the prepared lines' points (= route waypoint spacing)
REJOIN_M = 3.0  # m off the line beyond which a replanned route joins it with a curve
MIN_SPEED = 8.0  # m/s: the expert never plans to stop on a racing line


class RouteFollower:
    """Pure pursuit + PID along B routes. Call with states (B, 7); returns controls (B, 3)."""

    _last: np.ndarray  # pedal memory per car, set by set_routes

    def __init__(
        self,
        routes: Sequence[Route],
        dt: float,
        lookahead_m: float = 7.0,
        lookahead_s: float = 0.45,
        speed_scale: float = 1.0,
        params: VehicleParams = DEFAULT_PARAMS,
    ) -> None:
        self.dt, self.params = dt, params
        self.lookahead_m, self.lookahead_s, self.speed_scale = lookahead_m, lookahead_s, speed_scale
        self.pid = PID()
        self._win = np.arange(SEARCH_WINDOW)
        self._prev = np.arange(BRAKE_PREVIEW)
        p = params
        # everything the kernel needs, in one array (numba takes no dataclasses)
        self._consts = np.array(
            [
                p.lf,
                p.lr,
                p.wheelbase,
                p.delta_max,
                p.v_steer,
                p.mu * G * p.mass * p.lr / p.wheelbase,
                p.mu * G * p.mass * p.lf / p.wheelbase,
                p.mass,
                np.tan(np.pi / (2.0 * p.pac_c)) / p.pac_b,
                p.traction_force,
                p.power,
                p.brake_force,
                p.brake_front_share,
                lookahead_m,
                lookahead_s,
                speed_scale,
                BRAKE_G * p.mu * G,
                self.pid.kp,
                self.pid.ki,
                self.pid.i_limit,
                0.0,
            ]
        )
        self.set_routes(routes)

    def set_routes(self, routes: Sequence[Route], keep_state: bool = False) -> None:
        """Follow new routes (a replan); with `keep_state` the PID and pedal memory carry on
        (broadcast from a single car to a batch when needed)."""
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
        self._consts[20] = self.spacing
        nb = len(routes)
        self.idx = np.zeros(nb, dtype=int)
        self._rows = np.arange(nb)
        self.lateral = np.zeros(nb)
        if keep_state and hasattr(self, "_last"):
            self._last = np.broadcast_to(
                self._last[:1] if len(self._last) != nb else self._last, (nb, 2)
            ).copy()
            integ = self.pid.integral
            self.pid.integral = np.broadcast_to(
                integ[:1] if len(integ) != nb else integ, (nb,)
            ).copy()
            self.pid.prev = None
        else:
            self._last = np.zeros((nb, 2))
            self.pid.reset(nb)

    def clone_for(self, routes: Sequence[Route]) -> RouteFollower:
        """A follower of `routes` that starts from this one's controller memory (for rollouts
        that continue the live car)."""
        f = RouteFollower.__new__(RouteFollower)
        f.__dict__.update({k: v for k, v in self.__dict__.items() if k != "pid"})
        f.pid = PID(
            self.pid.kp, self.pid.ki, self.pid.kd, self.pid.i_limit, self.pid.integral.copy(), None
        )
        f.set_routes(routes, keep_state=True)
        return f

    def progress(self) -> np.ndarray:
        """Index of the waypoint each car has reached."""
        return self.idx.copy()

    def __call__(self, states: np.ndarray, k: int = 0) -> np.ndarray:
        s = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float64)
        out = np.empty((len(s), 3))
        _follow_rows(
            s,
            self.pts,
            self.idx,
            self.lateral,
            self.pid.integral,
            self._last,
            self._consts,
            self.dt,
            out,
        )
        return out

    def target(self) -> np.ndarray:
        return self.pts[self._rows, self.idx, :2]


@njit(cache=True)
def _follow_rows(
    S: np.ndarray,
    pts: np.ndarray,
    idx: np.ndarray,
    lateral: np.ndarray,
    integral: np.ndarray,
    last: np.ndarray,
    c: np.ndarray,
    dt: float,
    out: np.ndarray,
) -> None:
    """The expert's control law for each row of S (updates idx, lateral, integral, last):
    pure pursuit (rear axle, look-ahead max(l_min, t_l v)) plus yaw-rate damping towards the
    pursuit arc, lateral-error feedback and a front-slip limit; PID on the braking envelope of
    the route's speeds; traction and brake limits inside the friction circle; pedal slew."""
    lf, lr, wb, dmax, vsteer = c[0], c[1], c[2], c[3], c[4]
    mu_f, mu_r, mass, a_peak = c[5], c[6], c[7], c[8]
    f_trac, power, f_brake, front = c[9], c[10], c[11], c[12]
    l_min, l_t, vscale, a_brake = c[13], c[14], c[15], c[16]
    kp, ki, ilim, spacing = c[17], c[18], c[19], c[20]
    m = pts.shape[1]
    step = PEDAL_RATE * dt
    for b in range(S.shape[0]):
        x, y, yaw, vx, vy, r = S[b, 0], S[b, 1], S[b, 2], S[b, 3], S[b, 4], S[b, 5]
        best, bi = 1e300, idx[b]
        for j in range(idx[b], min(idx[b] + SEARCH_WINDOW, m)):
            d2 = (pts[b, j, 0] - x) ** 2 + (pts[b, j, 1] - y) ** 2
            if d2 < best:
                best, bi = d2, j
        idx[b] = bi
        v = np.hypot(vx, vy)
        j1 = min(bi + 1, m - 1)
        tx, ty = pts[b, j1, 0] - pts[b, bi, 0], pts[b, j1, 1] - pts[b, bi, 1]
        tn = max(np.hypot(tx, ty), 1e-9)
        lat = (tx * (y - pts[b, bi, 1]) - ty * (x - pts[b, bi, 0])) / tn
        lateral[b] = lat
        # pure pursuit towards the look-ahead waypoint
        ld = max(l_min, l_t * v)
        ti = min(bi + int(np.ceil(ld / spacing)), m - 1)
        cy, sy = np.cos(yaw), np.sin(yaw)
        rx, ry = x - lr * cy, y - lr * sy
        dx, dy = pts[b, ti, 0] - rx, pts[b, ti, 1] - ry
        dist = max(np.hypot(dx, dy), 1e-3)
        alpha = np.arctan2(dy, dx) - yaw
        delta = np.arctan2(2.0 * wb * np.sin(alpha), dist)
        r_err = v * np.tan(delta) / wb - r
        gain = YAW_DAMPING_OVER if np.sign(r) * -r_err > 0 else YAW_DAMPING
        delta = delta + gain * r_err - LATERAL_GAIN * lat
        vxe = max(abs(vx), 1.0)
        flow = np.arctan((vy + lf * r) / vxe)
        amax = PEAK_SLIP_SHARE * a_peak
        delta = min(max(delta, flow - amax), flow + amax)
        ratio = dmax / (1.0 + (abs(vx) / vsteer) ** 2)
        steer = min(max(delta / ratio, -1.0), 1.0)
        # speed: the fastest speed now from which every later reference is reachable
        v_ref = 1e300
        for q in range(BRAKE_PREVIEW):
            jq = min(bi + q, m - 1)
            vq = pts[b, jq, 2] * vscale
            v_ref = min(v_ref, np.sqrt(vq * vq + 2.0 * a_brake * q * spacing))
        v_ref = max(v_ref, MIN_SPEED)
        e = v_ref - v
        integral[b] = min(max(integral[b] + e * dt, -ilim), ilim)
        u = kp * e + ki * integral[b]
        throttle = min(max(u, 0.0), 1.0)
        brake = min(max(-u, 0.0), 1.0)
        if vx < 2.0 * V_GEAR + 0.5:  # near standstill the brake pedal means reverse
            brake = 0.0
        # friction circle: drive and brake force left beside the cornering load
        fy = mass * abs(v * r)
        fyr, fyf = fy * lf / wb, fy * lr / wb
        fx_r = np.sqrt(max((GRIP * mu_r) ** 2 - fyr * fyr, 0.0))
        fx_f = np.sqrt(max((GRIP * mu_f) ** 2 - fyf * fyf, 0.0))
        drive = min(f_trac, power / max(v, 1.0))
        throttle = min(throttle, fx_r / drive)
        brake = min(brake, fx_f / (f_brake * front), fx_r / (f_brake * (1.0 - front)))
        # ease off the pedals: a sudden release shifts grip between the axles and spins the car
        throttle = min(max(throttle, last[b, 0] - step), last[b, 0] + step)
        brake = min(max(brake, last[b, 1] - step), last[b, 1] + step)
        last[b, 0], last[b, 1] = throttle, brake
        out[b, 0], out[b, 1], out[b, 2] = steer, throttle, brake


def positions(states: np.ndarray) -> np.ndarray:
    return np.atleast_2d(states)[:, [X, Y]]


def prepared_lines(task: Any, corridor_m: float) -> list[np.ndarray]:
    """The task's expert laps as (N, 3) x, y, speed lines, kept `corridor_m` inside the track
    edges (some recorded laps brush the edge; the expert should not) and resampled every
    LINE_SPACING m."""
    key = (id(task), corridor_m)
    if key not in _LINES:
        lines = []
        for e in task.expert_trajectories:
            e = np.asarray(e, float)
            xyv = e[:, [1, 2, 3]] if e.shape[1] >= 8 else e[:, :3]  # (t, x, y, speed, ...)
            line = clamp_to_corridor(xyv, task.track, corridor_m)
            lines.append(resample(line, LINE_SPACING)[0])
        _LINES[key] = lines
    return _LINES[key]


_LINES: dict[tuple[int, float], list[np.ndarray]] = {}


class RacingExpert:
    """Blended's expert (Section 5.1): follows one expert lap (the fastest recorded one unless
    `line` is given) with PID speed and pure-pursuit steering; the route is replanned from the
    car's position every `replan_s`, so it rejoins the line after the user's excursions."""

    def __init__(self, params: Any, line: int | None = None) -> None:
        self.params, self.line_index = params, line
        self.follower: RouteFollower | None = None
        self._ticks = 0

    def reset(self, sim: Any) -> None:
        task = sim.task
        self.lines = prepared_lines(task, self.params.corridor_m)
        if self.line_index is None:
            times = [float(np.asarray(e)[-1, 0]) for e in task.expert_trajectories]
            self.line_index = int(np.argmin(times))
        self.line = self.lines[self.line_index]
        self.replan_ticks = max(int(round(self.params.replan_s / sim.dt)), 1)
        self.follower = RouteFollower(
            [self._route(sim.state)],
            sim.dt,
            self.params.lookahead_m,
            self.params.lookahead_s,
            self.params.speed_scale,
            sim.params,
        )
        self._ticks = 0

    def _route(self, state: np.ndarray) -> Route:
        i0 = nearest_index(self.line, state[:2])
        return plan_route(
            state[:2],
            self.line,
            (i0 + len(self.line) // 6) % len(self.line),
            i0,
            beyond_m=200.0,
            closed=True,
            uniform=True,
            rejoin_m=REJOIN_M,
        )

    def control(self, sim: Any) -> np.ndarray:
        if self.follower is None:
            self.reset(sim)
        assert self.follower is not None
        self._ticks += 1
        if self._ticks % self.replan_ticks == 0:
            self.follower.set_routes([self._route(sim.state)], keep_state=True)
        return self.follower(np.asarray(sim.state)[None, :])[0]

    def goal(self) -> tuple[float, float] | None:
        if self.follower is None:
            return None
        t = self.follower.target()[0]
        return float(t[0]), float(t[1])

    def close(self) -> None:
        self.follower = None
