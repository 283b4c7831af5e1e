"""Parking NMPC (Section 5.2): a finite-horizon nonlinear program over a kinematic bicycle with
obstacle and curb constraints, solved by IPOPT through casadi, warm-started from its last plan.

Model (the sim's kinematic regime, reference point the centre of gravity, v = vx signed):
    x' = v (cos psi - k sin psi),  y' = v (sin psi + k cos psi),  psi' = v tan(delta) / L,
    k = lr tan(delta) / L,  v' = a
discretised with explicit RK2 at `dt`. The body is covered by `N_CIRCLES` discs, obstacles (the
parked cars) likewise; each ego disc keeps out of each obstacle disc and on the road side of
the curb."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from server.sim.vehicle import DEFAULT_PARAMS, VehicleParams

N_CIRCLES = 4
MARGIN = 0.15  # clearance kept beyond the discs [m]


@dataclass(frozen=True)
class Box:
    """A rectangular obstacle: centre, heading, length along the heading, width across."""

    x: float
    y: float
    yaw: float
    length: float
    width: float


@dataclass(frozen=True)
class ParkingScene:
    """What the NMPC needs of the street: target pose, obstacles, and the curb as the half plane
    n . p >= c that the car must stay in (n = unit normal pointing to the road)."""

    goal: tuple[float, float, float]  # x, y, yaw of the parked car's centre
    obstacles: tuple[Box, ...]
    curb_normal: tuple[float, float]
    curb_offset: float


def disc_layout(length: float, width: float, n: int = N_CIRCLES) -> tuple[np.ndarray, float]:
    """Centres along the body (offsets from the centre) and the radius of n covering discs."""
    seg = length / n
    offs = -length / 2 + seg * (0.5 + np.arange(n))
    return offs, float(np.hypot(seg / 2, width / 2))


@dataclass
class Plan:
    t0: float  # sim time the plan starts at
    dt: float
    states: np.ndarray  # (N + 1, 4): x, y, psi, v
    controls: np.ndarray  # (N, 2): delta, a
    ok: bool
    solve_ms: float
    info: dict = field(default_factory=dict)

    def at(self, t: float) -> tuple[float, float]:
        """Planned road-wheel angle and speed at sim time t (held past the end)."""
        k = (t - self.t0) / self.dt
        n = len(self.controls)
        i = int(np.clip(np.floor(k), 0, n - 1))
        delta = float(self.controls[i, 0])
        kk = float(np.clip(k, 0, n))
        v = float(np.interp(kk, np.arange(n + 1), self.states[:, 3]))
        return delta, v


class ParkingNMPC:
    def __init__(
        self,
        scene: ParkingScene,
        horizon: int = 40,
        dt: float = 0.25,
        params: VehicleParams = DEFAULT_PARAMS,
        max_iter: int = 150,
    ) -> None:
        self.scene, self.n, self.dt, self.params = scene, horizon, dt, params
        self._build(max_iter)
        self._warm: tuple[np.ndarray, np.ndarray, float] | None = None

    def _build(self, max_iter: int) -> None:
        p, n, dt = self.params, self.n, self.dt
        L, lr = p.wheelbase, p.lr
        opti = ca.Opti()
        xs = opti.variable(4, n + 1)
        us = opti.variable(2, n)
        x0 = opti.parameter(4)
        d0 = opti.parameter()

        def f(x: ca.MX, u: ca.MX) -> ca.MX:
            td = ca.tan(u[0])
            k = lr * td / L
            return ca.vertcat(
                x[3] * (ca.cos(x[2]) - k * ca.sin(x[2])),
                x[3] * (ca.sin(x[2]) + k * ca.cos(x[2])),
                x[3] * td / L,
                u[1],
            )

        gx, gy, gpsi = self.scene.goal
        offs, r_ego = disc_layout(p.length, p.width)
        obst = []
        for b in self.scene.obstacles:
            o, r = disc_layout(b.length, b.width)
            for oi in o:
                obst.append((b.x + oi * np.cos(b.yaw), b.y + oi * np.sin(b.yaw), r))
        nx, ny = self.scene.curb_normal
        cost: ca.MX | float = 0  # a casadi expression once the first term is added
        opti.subject_to(xs[:, 0] == x0)
        rate = p.delta_rate * dt
        for k in range(n):
            xk, uk = xs[:, k], us[:, k]
            km = xk + 0.5 * dt * f(xk, uk)
            opti.subject_to(xs[:, k + 1] == xk + dt * f(km, uk))
            prev = d0 if k == 0 else us[0, k - 1]
            opti.subject_to(opti.bounded(-rate, uk[0] - prev, rate))
            if k > 0:
                cost += 2.0 * (us[1, k] - us[1, k - 1]) ** 2
            cost += 0.05 * uk[1] ** 2 + 0.1 * uk[0] ** 2
            x1 = xs[:, k + 1]
            cost += 0.2 * ((x1[0] - gx) ** 2 + (x1[1] - gy) ** 2) + 2.0 * (1 - ca.cos(x1[2] - gpsi))
        opti.subject_to(opti.bounded(-p.delta_max * 0.95, ca.vec(us[0, :]), p.delta_max * 0.95))
        opti.subject_to(opti.bounded(-3.0, ca.vec(us[1, :]), 2.5))
        opti.subject_to(opti.bounded(-min(p.reverse_top_speed * 0.7, 3.0), ca.vec(xs[3, :]), 5.0))
        for k in range(1, n + 1):
            c, s = ca.cos(xs[2, k]), ca.sin(xs[2, k])
            for oi in offs:
                ex, ey = xs[0, k] + oi * c, xs[1, k] + oi * s
                opti.subject_to(nx * ex + ny * ey >= self.scene.curb_offset + r_ego * 0.8)
                for ox, oy, orad in obst:
                    opti.subject_to((ex - ox) ** 2 + (ey - oy) ** 2 >= (r_ego + orad + MARGIN) ** 2)
        xe = xs[:, n]
        cost += 40.0 * ((xe[0] - gx) ** 2 + (xe[1] - gy) ** 2) + 80.0 * (1 - ca.cos(xe[2] - gpsi))
        cost += 20.0 * xe[3] ** 2
        opti.minimize(cost)
        opti.solver(
            "ipopt",
            {"print_time": False, "error_on_fail": False, "expand": True},
            {
                "print_level": 0,
                "sb": "yes",
                "max_iter": max_iter,
                "tol": 1e-4,
                "acceptable_tol": 1e-2,
                "acceptable_iter": 3,
                "warm_start_init_point": "yes",
                "mu_strategy": "adaptive",
            },
        )
        self.opti, self.xs, self.us, self.x0, self.d0 = opti, xs, us, x0, d0

    def _initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx, gy, gpsi = self.scene.goal
        w = np.linspace(0, 1, self.n + 1)
        xs = np.stack(
            [
                x0[0] + (gx - x0[0]) * w,
                x0[1] + (gy - x0[1]) * w,
                x0[2] + np.angle(np.exp(1j * (gpsi - x0[2]))) * w,
                np.zeros_like(w),
            ]
        )
        return xs, np.zeros((2, self.n))

    def solve(self, x0: np.ndarray, delta0: float, t0: float = 0.0) -> Plan:
        """Plan from state x0 = (x, y, psi, v) with road-wheel angle delta0."""
        x0 = np.asarray(x0, dtype=float)
        if self._warm is None:
            gx, gu = self._initial_guess(x0)
        else:
            # shift the previous plan by the time elapsed (whole steps), repeat the end
            px, pu, pt0 = self._warm
            shift = int(np.clip(round((t0 - pt0) / self.dt), 0, self.n - 1))
            gx = np.concatenate([px[:, shift:], np.repeat(px[:, -1:], shift, axis=1)], axis=1)
            gu = np.concatenate([pu[:, shift:], np.repeat(pu[:, -1:], shift, axis=1)], axis=1)
            gx[:, 0] = x0
        self.opti.set_value(self.x0, x0)
        self.opti.set_value(self.d0, float(delta0))
        self.opti.set_initial(self.xs, gx)
        self.opti.set_initial(self.us, gu)
        t = time.perf_counter()
        try:
            sol = self.opti.solve()
            stats = sol.stats()
            ok = bool(stats.get("success", False)) or stats.get("return_status") in (
                "Solved_To_Acceptable_Level",
                "Maximum_Iterations_Exceeded",
            )
            xv, uv = np.asarray(sol.value(self.xs)), np.asarray(sol.value(self.us))
            status = stats.get("return_status", "")
        except RuntimeError as exc:  # IPOPT failed hard: keep the guess, report it
            ok, xv, uv, status = False, gx, gu, f"error: {exc}"[:120]
        ms = (time.perf_counter() - t) * 1000.0
        feasible = np.isfinite(xv).all() and np.isfinite(uv).all()
        ok = ok and feasible
        if ok:
            self._warm = (xv, uv.reshape(2, -1), t0)
        else:
            self._warm = None
        return Plan(
            t0, self.dt, xv.T.copy(), uv.reshape(2, -1).T.copy(), ok, ms, {"status": status}
        )

    def reset(self) -> None:
        self._warm = None
