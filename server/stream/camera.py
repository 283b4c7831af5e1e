"""Chase camera: behind and above the car, looking ahead, with a smoothed heading.

The camera's heading follows the car's with a first-order lag (time constant `tau_s`), so a
sharp steering input swings the view gently instead of snapping it; its position stays tied to
the car's so that the car is always where the participant expects it on screen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ChaseParams:
    back_m: float = 7.5  # distance behind the car's centre
    height_m: float = 3.2  # camera height above the ground
    ahead_m: float = 9.0  # the look-at point, ahead of the car's centre
    look_height_m: float = 0.8
    tau_s: float = 0.22  # heading lag time constant
    fov_rad: float = math.radians(65.0)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ChaseCamera:
    """Turns car poses into camera (position, look_at) pairs, one call per tick."""

    def __init__(self, params: ChaseParams | None = None) -> None:
        self.params = params or ChaseParams()
        self._yaw: float | None = None

    def reset(self) -> None:
        self._yaw = None

    def update(self, x: float, y: float, yaw: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance the smoothed heading by `dt` seconds towards `yaw`; return the camera
        position and look-at point in world coordinates (z up)."""
        p = self.params
        if self._yaw is None or dt <= 0.0:
            self._yaw = yaw if self._yaw is None else self._yaw
        else:
            gain = 1.0 - math.exp(-dt / p.tau_s)
            self._yaw = _wrap(self._yaw + gain * _wrap(yaw - self._yaw))
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        position = np.array([x - p.back_m * c, y - p.back_m * s, p.height_m])
        look_at = np.array([x + p.ahead_m * c, y + p.ahead_m * s, p.look_height_m])
        return position, look_at
