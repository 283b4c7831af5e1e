"""PID speed control mapped onto the car's pedals (throttle forwards, brake to slow down)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PID:
    """u = kp e + ki integral(e) + kd de/dt, vectorised over a batch (state arrays of shape (B,)).

    The integral is clamped (anti-windup) so a long braking zone does not leave it saturated."""

    kp: float = 0.5
    ki: float = 0.05
    kd: float = 0.0
    i_limit: float = 4.0
    integral: np.ndarray = field(default_factory=lambda: np.zeros(1))
    prev: np.ndarray | None = None

    def reset(self, batch: int = 1) -> None:
        self.integral = np.zeros(batch)
        self.prev = None

    def __call__(self, error: np.ndarray, dt: float) -> np.ndarray:
        e = np.asarray(error, dtype=float)
        if self.integral.shape != e.shape:
            self.integral = np.zeros_like(e)
            self.prev = None
        self.integral = np.clip(self.integral + e * dt, -self.i_limit, self.i_limit)
        de = np.zeros_like(e) if self.prev is None else (e - self.prev) / dt
        self.prev = e
        return self.kp * e + self.ki * self.integral + self.kd * de


def pedals(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A signed longitudinal command to (throttle, brake) in [0, 1] each."""
    return np.clip(u, 0.0, 1.0), np.clip(-u, 0.0, 1.0)
