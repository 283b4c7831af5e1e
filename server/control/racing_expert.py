"""The racing expert (Section 5.1): a PID speed controller and a pure-pursuit steering controller
following the waypoints of a route planned towards a goal on an expert trajectory.

`RouteFollower` runs B routes at once, so the same code drives the live car (B = 1) and the B
candidates of a PSN beam rollout."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from server.control.pid import PID, pedals
from server.control.pure_pursuit import pure_pursuit_delta, steer_command
from server.control.route_planner import (
    Route,
    clamp_to_corridor,
    nearest_index,
    plan_route,
    resample,
)
from server.sim.vehicle import DEFAULT_PARAMS, V_GEAR, VX, VY, YAW_RATE, G, VehicleParams, X, Y

SEARCH_WINDOW = 40  # waypoints searched ahead of the last match each tick (1 m apart)
BRAKE_PREVIEW = 120  # waypoints over which the braking envelope is taken
BRAKE_G = 0.7  # deceleration the expert plans with, as a fraction of mu * g
GRIP = 0.9  # share of the friction circle the expert uses
PEAK_SLIP_SHARE = 0.8  # of the slip angle at the tyre force peak
YAW_DAMPING = 0.08  # s: road-wheel angle per unit yaw-rate error
YAW_DAMPING_OVER = 0.25  # s: the same when the car over-rotates
PEDAL_RATE = 3.0  # 1/s: fastest pedal change
GRIP_LIMITS = True
LATERAL_GAIN = 0.02  # rad of road-wheel angle per m off the route
LINE_SPACING = 1.0  # m between the prepared lines' points (= route waypoint spacing)
MIN_SPEED = 8.0  # m/s: the expert never plans to stop on a racing line


class RouteFollower:
    """Pure pursuit + PID along B routes. Call with states (B, 7); returns controls (B, 3)."""

    def __init__(self, routes: Sequence[Route], dt: float, lookahead_m: float = 7.0,
                 lookahead_s: float = 0.45, speed_scale: float = 1.0,
                 params: VehicleParams = DEFAULT_PARAMS) -> None:
        self.dt, self.params = dt, params
        self.lookahead_m, self.lookahead_s, self.speed_scale = lookahead_m, lookahead_s, speed_scale
        self.pid = PID()
        self._win = np.arange(SEARCH_WINDOW)
        self._prev = np.arange(BRAKE_PREVIEW)
        self._a_brake = BRAKE_G * params.mu * G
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
        nb = len(routes)
        self.idx = np.zeros(nb, dtype=int)
        self._rows = np.arange(nb)
        self.lateral = np.zeros(nb)
        if keep_state and hasattr(self, "_last"):
            self._last = np.broadcast_to(self._last[:1] if len(self._last) != nb else self._last,
                                         (nb, 2)).copy()
            integ = self.pid.integral
            self.pid.integral = np.broadcast_to(integ[:1] if len(integ) != nb else integ,
                                                (nb,)).copy()
            self.pid.prev = None
        else:
            self._last = np.zeros((nb, 2))
            self.pid.reset(nb)

    def clone_for(self, routes: Sequence[Route]) -> RouteFollower:
        """A follower of `routes` that starts from this one's controller memory (for rollouts
        that continue the live car)."""
        f = RouteFollower.__new__(RouteFollower)
        f.__dict__.update({k: v for k, v in self.__dict__.items() if k != "pid"})
        f.pid = PID(self.pid.kp, self.pid.ki, self.pid.kd, self.pid.i_limit,
                    self.pid.integral.copy(), None)
        f.set_routes(routes, keep_state=True)
        return f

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
        ld = np.maximum(self.lookahead_m, self.lookahead_s * v)
        ti = np.minimum(self.idx + np.ceil(ld / self.spacing).astype(int), self.pts.shape[1] - 1)
        target = self.pts[rows, ti, :2]
        # signed offset from the route (positive left), for the lateral-error feedback
        nxt = self.pts[rows, np.minimum(self.idx + 1, self.pts.shape[1] - 1), :2]
        here = self.pts[rows, self.idx, :2]
        tang = nxt - here
        tang /= np.maximum(np.hypot(tang[:, 0], tang[:, 1]), 1e-9)[:, None]
        rel = s[:, :2] - here
        self.lateral = tang[:, 0] * rel[:, 1] - tang[:, 1] * rel[:, 0]
        steer = self._steer(s, target, v)
        # braking envelope: the fastest speed now from which every later reference is reachable
        pj = np.minimum(self.idx[:, None] + self._prev, self.pts.shape[1] - 1)
        vj = self.pts[rows[:, None], pj, 2] * self.speed_scale
        dist = self._prev * self.spacing
        v_ref = np.maximum(np.sqrt(vj**2 + 2.0 * self._a_brake * dist).min(axis=1), MIN_SPEED)
        throttle, brake = pedals(self.pid(v_ref - v, self.dt))
        # near standstill the brake pedal means reverse (server/sim/vehicle.py): never use it
        brake = np.where(s[:, VX] < 2.0 * V_GEAR + 0.5, 0.0, brake)
        if GRIP_LIMITS:
            throttle, brake = self._grip_limits(s, v, throttle, brake)
        # ease off the pedals: a sudden release shifts grip between the axles and spins the car
        step = PEDAL_RATE * self.dt
        throttle = np.clip(throttle, self._last[:, 0] - step, self._last[:, 0] + step)
        brake = np.clip(brake, self._last[:, 1] - step, self._last[:, 1] + step)
        self._last = np.stack([throttle, brake], axis=1)
        return np.stack([steer, throttle, brake], axis=1)

    def _steer(self, s: np.ndarray, target: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pure pursuit, plus yaw-rate damping towards the pursuit arc's yaw rate v * kappa:
        at racing speeds the tyres lag the geometric law and plain pure pursuit weaves."""
        p = self.params
        delta = pure_pursuit_delta(s, target, p)
        kappa = np.tan(delta) / p.wheelbase
        r_err = v * kappa - s[:, YAW_RATE]
        # damp harder when the car rotates faster than the arc asks (oversteer)
        over = np.sign(s[:, YAW_RATE]) * -r_err > 0
        delta = delta + np.where(over, YAW_DAMPING_OVER, YAW_DAMPING) * r_err
        # pure pursuit is kinematic: at racing speeds the tyres' slip makes it run wide
        delta = delta - LATERAL_GAIN * self.lateral
        # never ask the front tyres for more than their peak slip: past it (Pacejka C > 1) the
        # force falls off and more lock only ploughs on
        vxe = np.maximum(np.abs(s[:, VX]), 1.0)
        flow = np.arctan((s[:, VY] + p.lf * s[:, YAW_RATE]) / vxe)
        a_max = PEAK_SLIP_SHARE * np.tan(np.pi / (2.0 * p.pac_c)) / p.pac_b
        delta = np.clip(delta, flow - a_max, flow + a_max)
        return steer_command(delta, s[:, VX], p)

    def _grip_limits(self, s: np.ndarray, v: np.ndarray, throttle: np.ndarray,
                     brake: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keep the tyres inside their friction circle, as a driver feels for grip: the drive
        force the rear can take beside its cornering load (traction control), and a brake
        force that locks neither axle."""
        p = self.params
        fzf, fzr = p.mass * G * p.lr / p.wheelbase, p.mass * G * p.lf / p.wheelbase
        lat = p.mass * np.abs(v * s[:, YAW_RATE])  # centripetal force now
        fyr = lat * p.lf / p.wheelbase
        fyf = lat * p.lr / p.wheelbase
        fx_r = np.sqrt(np.maximum((GRIP * p.mu * fzr) ** 2 - fyr**2, 0.0))
        fx_f = np.sqrt(np.maximum((GRIP * p.mu * fzf) ** 2 - fyf**2, 0.0))
        drive = np.minimum(p.traction_force, p.power / np.maximum(v, 1.0))
        throttle = np.minimum(throttle, fx_r / drive)
        b_max = np.minimum(fx_f / (p.brake_force * p.brake_front_share),
                           fx_r / (p.brake_force * (1.0 - p.brake_front_share)))
        return throttle, np.minimum(brake, b_max)

    def target(self) -> np.ndarray:
        return self.pts[self._rows, self.idx, :2]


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
        self.follower = RouteFollower([self._route(sim.state)], sim.dt, self.params.lookahead_m,
                                      self.params.lookahead_s, self.params.speed_scale,
                                      sim.params)
        self._ticks = 0

    def _route(self, state: np.ndarray) -> Route:
        i0 = nearest_index(self.line, state[:2])
        return plan_route(state[:2], self.line, (i0 + len(self.line) // 6) % len(self.line), i0,
                          beyond_m=200.0, closed=True, uniform=True)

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
