"""Chase camera: behind and above the car, looking ahead, with a smoothed heading.

The camera's heading follows the car's with a first-order lag (time constant `tau_s`), so a
sharp steering input swings the view gently instead of snapping it; its position stays tied to
the car's so that the car is always where the participant expects it on screen.

We realise it by moving the world, not the camera: every client's camera sits still in a "chase
frame" (origin at the car, x along the smoothed heading), and each tick moves the world node by
the inverse of that frame and turns the car by its heading minus the camera's. This is one set
of broadcast messages per tick whatever the number of clients, and the car and the world always
move in the same message batch (a per-client camera message travels in a separate frame from
scene updates, so the car would judder against the view).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ChaseParams:
    back_m: float = 7.5  # camera distance behind the car's centre
    height_m: float = 3.2  # camera height above the ground
    ahead_m: float = 9.0  # the look-at point, ahead of the car's centre
    look_height_m: float = 0.8
    tau_s: float = 0.22  # heading lag time constant
    fov_rad: float = math.radians(65.0)

    def camera_position(self) -> tuple[float, float, float]:
        """Where every client's camera sits, in the chase frame."""
        return (-self.back_m, 0.0, self.height_m)

    def camera_look_at(self) -> tuple[float, float, float]:
        return (self.ahead_m, 0.0, self.look_height_m)


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ChaseCamera:
    """The chase frame's heading, smoothed tick by tick."""

    def __init__(self, params: ChaseParams | None = None) -> None:
        self.params = params or ChaseParams()
        self.yaw: float | None = None

    def reset(self) -> None:
        self.yaw = None

    def update(self, yaw: float, dt: float) -> float:
        """Advance the camera heading by `dt` seconds towards the car's `yaw`; return it."""
        if self.yaw is None:
            self.yaw = yaw
        elif dt > 0.0:
            gain = 1.0 - math.exp(-dt / self.params.tau_s)
            self.yaw = wrap(self.yaw + gain * wrap(yaw - self.yaw))
        return self.yaw

    @staticmethod
    def world_transform(x: float, y: float, cam_yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, wxyz) of the world node: the inverse of the chase frame at (x, y, cam_yaw),
        so that world point (x, y) lands at the chase frame's origin."""
        c, s = math.cos(cam_yaw), math.sin(cam_yaw)
        # R(-cam_yaw) @ -(x, y)
        position = np.array([-(c * x + s * y), -(-s * x + c * y), 0.0])
        wxyz = np.array([math.cos(-cam_yaw / 2.0), 0.0, 0.0, math.sin(-cam_yaw / 2.0)])
        return position, wxyz
