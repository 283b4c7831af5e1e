"""Full-size vehicle: a dynamic single-track ("bicycle") model with Pacejka tyres limited by a
friction circle, blended into a kinematic model at parking speeds. Vectorised over any leading
dimensions so that the live simulation (shape (7,)) and batch rollouts (shape (B, 7)) share one
implementation.

State (the contract's columns, body-frame velocities at the centre of gravity):
    X, Y      world position [m]
    YAW       heading psi [rad], counter-clockwise from +x
    VX, VY    longitudinal / lateral velocity in the body frame [m/s]
    YAW_RATE  r [rad/s]
    STEER     actual road-wheel angle delta [rad] (after the steering rate limit)

Control: steer in [-1, 1] (positive = left), throttle in [0, 1], brake in [0, 1].

Reverse (keyboard-friendly, like most driving games; stateless, so snapshots stay tiny):
    moving forward (vx > V_GEAR) or stopped with throttle >= brake: throttle drives forward,
        brake brakes;
    moving backward (vx < -V_GEAR) or stopped with brake > throttle: brake drives in reverse
        (force `reverse_force`, tapering to 0 at `reverse_top_speed`), throttle brakes.
So "arrow down" brakes, then reverses once the car is stopped (braking never overshoots
through zero speed, so the car does stop first).

Equations (explicit Euler with `substeps` per control tick), delta = steering angle:
    delta_cmd = steer * delta_max / (1 + (|vx| / v_steer)^2)      speed-sensitive ratio
    d(delta)/dt = clip((delta_cmd - delta) / dt, -delta_rate, delta_rate)
    slip angles  a_f = delta - atan((vy + lf r) / |vx|_eps),  a_r = -atan((vy - lr r) / |vx|_eps)
    loads        Fz_f = m g lr / L - dFz,  Fz_r = m g lf / L + dFz,  dFz = (drive - F_res) h_cg / L
    longitudinal Fx_r = drive - brake_r (rear-wheel drive), Fx_f = -brake_f, each |Fx| <= mu Fz
        drive = throttle * min(F_trac, P_max / max(vx, 1)), limited to tc * mu Fz_r (traction
        control, so that full throttle does not spin the car; lifting or braking mid-corner can)
    friction circle  D_i = sqrt((mu Fz_i)^2 - Fx_i^2)
    Pacejka (simple) Fy_i = D_i sin(C atan(B_i a_i))      (falls off past the peak: spins)
    (rear tyres wider: mu_rear > mu, B_rear > B, so the car understeers at the limit unless it
    is braked or lifted mid-corner)
    vx' = (Fx_r + Fx_f cos(delta) - Fy_f sin(delta) - F_drag - F_roll) / m + vy r
    vy' = (Fy_r + Fx_f sin(delta) + Fy_f cos(delta)) / m - vx r
    r'  = (lf (Fy_f cos(delta) + Fx_f sin(delta)) - lr Fy_r) / Iz
    F_drag = 0.5 rho CdA vx |vx|,  F_roll = c_rr m g sign(vx)
    x' = vx cos(psi) - vy sin(psi),  y' = vx sin(psi) + vy cos(psi),  psi' = r
Kinematic model (no tyre slip), used below `v_kin_lo` and when reversing:
    vy = vx lr tan(delta) / L,  r = vx tan(delta) / L
and a linear blend of the two between `v_kin_lo` and `v_kin_hi` (the dynamic model is singular at
standstill). Braking never reverses the sign of vx within a step, so the car stops cleanly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

X, Y, YAW, VX, VY, YAW_RATE, STEER = range(7)
STATE_DIM = 7
STATE_NAMES = ("x", "y", "yaw", "vx", "vy", "yaw_rate", "steer")
CONTROL_NAMES = ("steer", "throttle", "brake")
G = 9.81
V_GEAR = 0.05  # |vx| at or below which the car counts as stopped (reverse convention) [m/s]


@dataclass(frozen=True)
class VehicleParams:
    """A rear-driven sports car of about 4.5 m x 1.8 m, 1450 kg, 300 kW."""

    length: float = 4.5  # body length [m]
    width: float = 1.8  # body width [m]
    height: float = 1.3  # body height [m] (rendering and the pybullet body)
    mass: float = 1450.0  # [kg]
    iz: float = 2100.0  # yaw inertia [kg m^2]
    lf: float = 1.2  # CoG to front axle [m]
    lr: float = 1.4  # CoG to rear axle [m]
    mu: float = 1.3  # tyre-road friction (sticky road tyres), front
    mu_rear: float = 1.5  # rear (wider tyres)
    pac_b: float = 10.0  # Pacejka stiffness factor, front
    pac_b_rear: float = 12.0  # rear: stiffer (wider rear tyres): a stable, understeering car
    pac_c: float = 1.3  # Pacejka shape factor (> 1: force falls ~11 % past the peak slip)
    power: float = 300e3  # peak engine power [W]
    traction_force: float = 12e3  # max drive force at low speed [N]
    brake_force: float = 18e3  # max total brake force [N] (about 1.25 g)
    brake_front_share: float = 0.7
    reverse_force: float = 4.5e3  # drive force in reverse [N]
    reverse_top_speed: float = 5.0  # [m/s]
    cda: float = 0.75  # drag area Cd * A [m^2]
    rho: float = 1.225  # air density [kg/m^3]
    c_rr: float = 0.012  # rolling resistance coefficient
    delta_max: float = 0.55  # full-lock road-wheel angle [rad]
    delta_rate: float = 1.2  # steering rate limit [rad/s]
    v_steer: float = 30.0  # speed at which full steer command gives half the lock [m/s]
    v_kin_lo: float = 3.0  # below: purely kinematic [m/s]
    v_kin_hi: float = 6.0  # above: purely dynamic [m/s]
    substeps: int = 2  # integration steps per control tick
    h_cg: float = 0.40  # centre-of-gravity height, for longitudinal load transfer [m]
    traction_control: float = 0.9  # drive force <= this share of the rear axle's grip

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    def top_speed(self) -> float:
        """Speed where engine power equals aerodynamic plus rolling drag power [m/s]."""
        lo, hi = 1.0, 200.0
        for _ in range(60):  # bisection on P - (0.5 rho CdA v^2 + c_rr m g) v
            v = 0.5 * (lo + hi)
            if self.power > (0.5 * self.rho * self.cda * v * v + self.c_rr * self.mass * G) * v:
                lo = v
            else:
                hi = v
        return lo


DEFAULT_PARAMS = VehicleParams()


@njit(cache=True)
def _clamp_rows(U: np.ndarray, out: np.ndarray) -> None:
    for i in range(U.shape[0]):
        for j in range(3):
            v = U[i, j]
            lo = -1.0 if j == 0 else 0.0
            out[i, j] = 0.0 if v != v else min(max(v, lo), 1.0)  # v != v: NaN


def clamp_control(u: np.ndarray) -> np.ndarray:
    """Clamp a control (..., 3) into its box (steer [-1, 1], throttle and brake [0, 1]); NaN
    becomes 0. Raises on a wrong shape."""
    u = np.asarray(u, dtype=np.float64)
    if u.shape[-1:] != (3,):
        raise ValueError(f"control must have shape (..., 3): steer, throttle, brake; got {u.shape}")
    if u.ndim == 1:  # one control, twice a tick: the same kernel without the reshaping
        out1 = np.empty((1, 3))
        _clamp_rows(u[None, :], out1)
        return out1[0]
    flat = np.ascontiguousarray(u).reshape(-1, 3)
    out = np.empty_like(flat)
    _clamp_rows(flat, out)
    return out.reshape(u.shape)


def make_state(x: float = 0.0, y: float = 0.0, yaw: float = 0.0, vx: float = 0.0) -> np.ndarray:
    s = np.zeros(STATE_DIM)
    s[X], s[Y], s[YAW], s[VX] = x, y, yaw, vx
    return s


def speed(state: np.ndarray) -> np.ndarray:
    """Signed speed along the heading, |v| with the sign of vx [m/s]."""
    return np.sign(state[..., VX]) * np.hypot(state[..., VX], state[..., VY])


def paper_state(state: np.ndarray) -> np.ndarray:
    """The paper's 10-vector (x, y, z, yaw, pitch, roll, vx, vy, vz, yaw_rate), world-frame
    velocities; z, pitch, roll, vz are 0 on flat ground."""
    state = np.asarray(state, dtype=np.float64)
    out = np.zeros(state.shape[:-1] + (10,))
    c, s = np.cos(state[..., YAW]), np.sin(state[..., YAW])
    out[..., 0], out[..., 1], out[..., 3] = state[..., X], state[..., Y], state[..., YAW]
    out[..., 6] = state[..., VX] * c - state[..., VY] * s
    out[..., 7] = state[..., VX] * s + state[..., VY] * c
    out[..., 9] = state[..., YAW_RATE]
    return out


_PARAM_FIELDS = (
    "mass",
    "iz",
    "lf",
    "lr",
    "mu",
    "pac_b",
    "pac_c",
    "power",
    "traction_force",
    "brake_force",
    "brake_front_share",
    "reverse_force",
    "reverse_top_speed",
    "cda",
    "rho",
    "c_rr",
    "delta_max",
    "delta_rate",
    "v_steer",
    "v_kin_lo",
    "v_kin_hi",
    "substeps",
    "h_cg",
    "traction_control",
    "pac_b_rear",
    "mu_rear",
)


def param_vector(params: VehicleParams) -> np.ndarray:
    """The parameters as the flat float vector the compiled kernel reads."""
    return np.array([float(getattr(params, f)) for f in _PARAM_FIELDS])


@njit(cache=True, fastmath=False)
def step_rows(S: np.ndarray, U: np.ndarray, P: np.ndarray, dt: float, out: np.ndarray) -> None:
    """The kernel of `step` for rows S (N, 7), U (N, 3), written into out (N, 7) (may be S).

    Compiled (numba) because a tick needs dozens of small per-force expressions, and as numpy
    calls their overhead alone would dominate the tick (figures: docs/performance.md); the
    equations are those of the module docstring, in the same order."""
    (
        m,
        iz,
        lf,
        lr,
        mu,
        pb,
        pc,
        pw,
        ftr,
        fbr,
        fshare,
        frev,
        vrev,
        cda,
        rho,
        crr,
        dmax,
        drate,
        vsteer,
        vlo,
        vhi,
        nsub,
        hcg,
        tc,
    ) = (
        P[0],
        P[1],
        P[2],
        P[3],
        P[4],
        P[5],
        P[6],
        P[7],
        P[8],
        P[9],
        P[10],
        P[11],
        P[12],
        P[13],
        P[14],
        P[15],
        P[16],
        P[17],
        P[18],
        P[19],
        P[20],
        int(P[21]),
        P[22],
        P[23],
    )
    pbr, mur = P[24], P[25]
    h = dt / nsub
    L = lf + lr
    fzf0 = m * G * lr / L
    fzr0 = m * G * lf / L
    for i in range(S.shape[0]):
        x, y, psi, vx, vy, r, delta = S[i, 0], S[i, 1], S[i, 2], S[i, 3], S[i, 4], S[i, 5], S[i, 6]
        steer, throttle, brake = U[i, 0], U[i, 1], U[i, 2]
        # reverse convention: decided once per tick from the speed at its start
        rev = (vx < -V_GEAR) or (vx <= V_GEAR and brake > throttle)
        pedal_drive = brake if rev else throttle
        pedal_brake = throttle if rev else brake
        for _ in range(nsub):
            avx = abs(vx)
            delta_cmd = steer * dmax / (1.0 + (avx / vsteer) ** 2)
            delta += min(max(delta_cmd - delta, -drate * h), drate * h)
            if rev:
                drive = -pedal_drive * frev * min(max(1.0 + vx / vrev, 0.0), 1.0)
            else:
                drive = pedal_drive * min(ftr, pw / max(vx, 1.0))
            fb = pedal_brake * fbr + crr * m * G + 0.5 * rho * cda * vx * vx
            # resistive forces oppose motion but never reverse it within a substep
            fb = -np.sign(vx) * min(fb, m * avx / h)
            # longitudinal load transfer from the demanded acceleration
            dfz = (drive + fb) * hcg / L
            mu_f = mu * max(fzf0 - dfz, 0.1 * fzf0)
            mu_r = mur * max(fzr0 + dfz, 0.1 * fzr0)
            drive = min(max(drive, -tc * mu_r), tc * mu_r)  # traction control
            fxr = min(max(drive + fb * (1.0 - fshare), -mu_r), mu_r)
            fxf = min(max(fb * fshare, -mu_f), mu_f)
            vxe = max(avx, 1.0)
            af = delta - np.arctan((vy + lf * r) / vxe)
            ar = -np.arctan((vy - lr * r) / vxe)
            fyf = np.sqrt(max(mu_f * mu_f - fxf * fxf, 0.0)) * np.sin(pc * np.arctan(pb * af))
            fyr = np.sqrt(max(mu_r * mu_r - fxr * fxr, 0.0)) * np.sin(pc * np.arctan(pbr * ar))
            cd, sd = np.cos(delta), np.sin(delta)
            vx_new = vx + h * ((fxr + fxf * cd - fyf * sd) / m + vy * r)
            vy_dyn = vy + h * ((fyr + fxf * sd + fyf * cd) / m - vx * r)
            r_dyn = r + h * ((lf * (fyf * cd + fxf * sd) - lr * fyr) / iz)
            # kinematic blend at parking speeds and in reverse
            w = min(max((vx_new - vlo) / (vhi - vlo), 0.0), 1.0)
            td = np.tan(delta) / L
            vy = w * vy_dyn + (1.0 - w) * (vx_new * lr * td)
            r = w * r_dyn + (1.0 - w) * (vx_new * td)
            vx = vx_new
            psi += h * r
            c, s = np.cos(psi), np.sin(psi)
            x += h * (vx * c - vy * s)
            y += h * (vx * s + vy * c)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = x, y, psi, vx
        out[i, 4], out[i, 5], out[i, 6] = vy, r, delta


def step(
    state: np.ndarray,
    control: np.ndarray,
    params: VehicleParams = DEFAULT_PARAMS,
    dt: float = 1.0 / 60.0,
) -> np.ndarray:
    """Advance `state` (..., 7) by one control tick under `control` (..., 3) (see module doc);
    returns a new array. The control must already be in its box (`clamp_control`)."""
    S = np.ascontiguousarray(state, dtype=np.float64).reshape(-1, STATE_DIM)
    U = np.ascontiguousarray(
        np.broadcast_to(control, np.shape(state)[:-1] + (3,)), dtype=np.float64
    ).reshape(-1, 3)
    out = np.empty_like(S)
    step_rows(S, U, _param_cache(params), dt, out)
    return out.reshape(np.shape(state))


_PARAM_VECTORS: dict[VehicleParams, np.ndarray] = {}


def _param_cache(params: VehicleParams) -> np.ndarray:
    vec = _PARAM_VECTORS.get(params)
    if vec is None:
        vec = _PARAM_VECTORS[params] = param_vector(params)
    return vec


def footprint(state: np.ndarray, params: VehicleParams = DEFAULT_PARAMS) -> np.ndarray:
    """Corners (..., 4, 2) of the car's body rectangle, counter-clockwise from front-left."""
    c, s = np.cos(state[..., YAW]), np.sin(state[..., YAW])
    hl, hw = params.length / 2.0, params.width / 2.0
    loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    px = state[..., X, None] + loc[:, 0] * c[..., None] - loc[:, 1] * s[..., None]
    py = state[..., Y, None] + loc[:, 0] * s[..., None] + loc[:, 1] * c[..., None]
    return np.stack((px, py), axis=-1)
