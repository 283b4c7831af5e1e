"""Racing lines and friction-limited velocity profiles.

Minimum-curvature line: lateral offsets a_i (positive left) of the centreline c_i along its left
normal n_i, p_i = c_i + a_i n_i, minimising the summed squared second difference
sum_i |p_{i+1} - 2 p_i + p_{i-1}|^2 (proportional to curvature^2 at a fixed spacing) subject to
-w_right_i + margin <= a_i <= w_left_i - margin: a bounded linear least-squares problem.

Velocity profile on a line with curvature kappa_i and spacing ds_i, grip a_max = grip * mu * g:
    v_corner_i = sqrt(a_max / |kappa_i|)                      (capped at v_cap)
    forward pass  v_{i+1}^2 <= v_i^2 + 2 ds_i a_acc(v_i) sqrt(1 - (v_i^2 kappa_i / a_max)^2)
    backward pass v_i^2     <= v_{i+1}^2 + 2 ds_i a_brk sqrt(1 - (v_{i+1}^2 kappa_{i+1} / a_max)^2)
with a_acc(v) = (min(F_trac, P / v) - drag(v)) / m and a_brk = brake_share min(F_brake / m,
a_max) (a margin: braking loads the front and lightens the rear axle): the
friction circle shared between cornering and accelerating or braking. The loop is closed by
running the passes over the lap twice.

`expert_lines(task)`: the five lines the shipped racing experts follow (server/sim/data/, made
by scripts/gen_racing_experts.py)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from server.sim.track import Track
from server.sim.vehicle import G, VehicleParams

if TYPE_CHECKING:
    from server.sim.racing import RacingTask

LINE_MARGIN = 1.6  # racing lines keep this far inside the track edges [m]
SHIFT_SAMPLES = 8  # 16 m at the 2 m centreline spacing
EXPERT_NAMES = ("min_curvature", "centre_line", "late_apex", "early_apex", "mid_line")


def min_curvature_offsets(track: Track, margin: float) -> np.ndarray:
    """Offsets (N,) of the minimum-curvature line within `margin` of the edges: a sparse convex
    QP (pentadiagonal Hessian) solved with IPOPT through casadi."""
    import casadi as ca

    n = track.n
    nl = track.normal_left
    c = track.centerline
    a = ca.SX.sym("a", n)
    px = ca.DM(c[:, 0]) + a * ca.DM(nl[:, 0])
    py = ca.DM(c[:, 1]) + a * ca.DM(nl[:, 1])
    idx_n, idx_p = np.roll(np.arange(n), -1), np.roll(np.arange(n), 1)
    d2x = px[idx_n.tolist()] - 2 * px + px[idx_p.tolist()]
    d2y = py[idx_n.tolist()] - 2 * py + py[idx_p.tolist()]
    obj = ca.sumsqr(d2x) + ca.sumsqr(d2y)
    lo = -track.w_right + margin
    hi = track.w_left - margin
    if np.any(lo >= hi):
        raise ValueError("margin leaves no room on the track")
    solver = ca.nlpsol(
        "mincurv",
        "ipopt",
        {"x": a, "f": obj},
        {
            "ipopt.print_level": 0,
            "print_time": 0,
            "ipopt.sb": "yes",
            "ipopt.hessian_constant": "yes",
            "ipopt.jac_c_constant": "yes",
        },
    )
    res = solver(x0=np.zeros(n), lbx=lo, ubx=hi)
    return np.clip(np.asarray(res["x"]).reshape(-1), lo, hi)


def line_curvature(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curvature (N,) and forward spacing ds (N,) of a closed polyline."""
    nxt, prv = np.roll(xy, -1, axis=0), np.roll(xy, 1, axis=0)
    ds = np.linalg.norm(nxt - xy, axis=1)
    h_f = np.arctan2(*(nxt - xy).T[::-1])
    h_b = np.arctan2(*(xy - prv).T[::-1])
    dpsi = np.angle(np.exp(1j * (h_f - h_b)))
    return dpsi / (0.5 * (ds + np.roll(ds, 1))), ds


def speed_profile(
    xy: np.ndarray,
    params: VehicleParams,
    grip: float = 0.9,
    v_cap: float | None = None,
    brake_share: float = 0.8,
) -> np.ndarray:
    """Friction-limited speed (N,) along the closed line `xy` (see module doc)."""
    p = params
    kappa, ds = line_curvature(xy)
    kappa = np.convolve(np.r_[kappa[-2:], kappa, kappa[:2]], np.ones(5) / 5, mode="valid")
    a_max = grip * p.mu * G
    v_cap = v_cap if v_cap is not None else 0.95 * p.top_speed()
    v = np.minimum(np.sqrt(a_max / np.maximum(np.abs(kappa), 1e-6)), v_cap)
    n = len(v)

    def a_acc(vi: float) -> float:
        drive = min(
            p.traction_force, p.power / max(vi, 1.0), p.mu * p.mass * G * p.lf / p.wheelbase
        )
        return (drive - 0.5 * p.rho * p.cda * vi * vi - p.c_rr * p.mass * G) / p.mass

    a_brk = min(p.brake_force / p.mass, a_max) * brake_share
    for _ in range(2):
        for i in range(n):
            j = (i + 1) % n
            lat = min((v[i] ** 2 * abs(kappa[i]) / a_max) ** 2, 1.0)
            v[j] = min(
                v[j], np.sqrt(v[i] ** 2 + 2 * ds[i] * max(a_acc(v[i]), 0.0) * np.sqrt(1.0 - lat))
            )
        for i in range(n - 1, -1, -1):
            j = (i + 1) % n
            lat = min((v[j] ** 2 * abs(kappa[j]) / a_max) ** 2, 1.0)
            v[i] = min(v[i], np.sqrt(v[j] ** 2 + 2 * ds[i] * a_brk * np.sqrt(1.0 - lat)))
    return v


def lap_time(xy: np.ndarray, v: np.ndarray) -> float:
    """Time [s] to drive the closed line at speeds v (trapezoidal in 1/v)."""
    _, ds = line_curvature(xy)
    return float(np.sum(ds * 0.5 * (1.0 / v + 1.0 / np.roll(v, -1))))


def expert_lines(task: RacingTask) -> list[tuple[str, np.ndarray, float]]:
    """(name, lateral offsets (N,), grip share) of the five expert lines."""
    tr = task.track
    mc = min_curvature_offsets(tr, LINE_MARGIN)
    lo, hi = -tr.w_right + LINE_MARGIN, tr.w_left - LINE_MARGIN
    return [
        ("min_curvature", mc, 0.9),
        ("centre_line", np.zeros(tr.n), 0.9),
        ("late_apex", np.clip(np.roll(mc, SHIFT_SAMPLES), lo, hi), 0.88),
        ("early_apex", np.clip(np.roll(mc, -SHIFT_SAMPLES), lo, hi), 0.88),
        ("mid_line", 0.5 * mc, 0.9),
    ]
