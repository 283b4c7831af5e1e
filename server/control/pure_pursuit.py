"""Pure-pursuit steering and the steering command that produces a wanted road-wheel angle.

Vectorised over a leading batch dimension: state (..., 7), target (..., 2)."""

from __future__ import annotations

import numpy as np

from server.sim.vehicle import DEFAULT_PARAMS, VX, YAW, VehicleParams, X, Y


def steer_command(
    delta: np.ndarray, vx: np.ndarray, params: VehicleParams = DEFAULT_PARAMS
) -> np.ndarray:
    """Invert the vehicle's speed-sensitive steering ratio: the steer command in [-1, 1] whose
    commanded road-wheel angle is `delta` at longitudinal speed `vx`."""
    ratio = params.delta_max / (1.0 + (np.abs(vx) / params.v_steer) ** 2)
    return np.clip(delta / ratio, -1.0, 1.0)


def pure_pursuit_delta(
    state: np.ndarray,
    target: np.ndarray,
    params: VehicleParams = DEFAULT_PARAMS,
    reverse: bool = False,
) -> np.ndarray:
    """Road-wheel angle that puts the rear axle (forwards) or the front axle (reversing) on a
    circle through `target`: delta = atan(2 L sin(a) / l_d), a = bearing of the target."""
    yaw = state[..., YAW]
    c, s = np.cos(yaw), np.sin(yaw)
    off = -params.lr if not reverse else params.lf
    rx, ry = state[..., X] + off * c, state[..., Y] + off * s
    dx, dy = target[..., 0] - rx, target[..., 1] - ry
    ld = np.maximum(np.hypot(dx, dy), 1e-3)
    heading = yaw if not reverse else yaw + np.pi
    a = np.arctan2(dy, dx) - heading
    delta = np.arctan2(2.0 * params.wheelbase * np.sin(a), ld)
    return -delta if reverse else delta


def pure_pursuit_steer(
    state: np.ndarray,
    target: np.ndarray,
    params: VehicleParams = DEFAULT_PARAMS,
    reverse: bool = False,
) -> np.ndarray:
    """Steer command in [-1, 1] of pure pursuit towards `target`."""
    return steer_command(pure_pursuit_delta(state, target, params, reverse), state[..., VX], params)
