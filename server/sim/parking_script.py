"""A scripted parallel-parking manoeuvre from a stopped start beside the gap (the candidate
start-of-parking states), used by tests and to draw the expert manoeuvres. (The assistance's
NMPC expert lives in server/control.)

Classic two-arc manoeuvre, closed loop on the rear axle's pose (R = wheelbase / tan(full lock)):
  0. reverse straight until the rear axle is 2 R sin(theta) ahead of its final x, where
     cos(theta) = 1 - dy / (2 R) for the lateral distance dy still to cover;
  1. reverse at full right lock: the rear swings towards the curb, the heading psi grows;
  2. switch to full left lock when the second arc, which turns psi back to 0 and lowers the rear
     axle by R (1 - cos psi), would end at the spot's y (with a lead for the steering rate);
  3. reverse (or drive forward) straight, correcting heading and y, until the centre is at the
     spot's x; then brake to a stop."""

from __future__ import annotations

import numpy as np

from server.sim.parking import Spot
from server.sim.vehicle import VX, YAW, VehicleParams, X, Y

SPEED = 1.2  # manoeuvring speed [m/s]
CURB_CLEARANCE = 0.6  # aim the arcs this far outside the spot: the rear corner swings lower


class ParkingManeuver:
    def __init__(self, spot: Spot, params: VehicleParams) -> None:
        self.spot = spot
        self.p = params
        self.radius = params.wheelbase / np.tan(params.delta_max)
        self.phase = 0

    def _speed(self, v: float, target: float) -> tuple[float, float]:
        """(throttle, brake) holding signed speed `target` (reverse: brake drives)."""
        err = target - v
        if target < 0:  # reversing: brake pedal drives backwards, throttle brakes
            return float(np.clip(err * 1.5, 0, 1)), float(np.clip(-err * 1.5, 0, 1))
        return float(np.clip(err * 1.5, 0, 1)), float(np.clip(-err * 1.5, 0, 1))

    def __call__(self, state: np.ndarray) -> np.ndarray:
        p, sp = self.p, self.spot
        psi, v = float(state[YAW]), float(state[VX])
        ry = float(state[Y] - p.lr * np.sin(psi))  # rear axle
        steer = 0.0
        target_v = -SPEED
        if self.phase == 0:  # reverse straight to where the two arcs fit
            dy = max(ry - sp.y - CURB_CLEARANCE, 0.0)
            theta = np.arccos(np.clip(1.0 - dy / (2.0 * self.radius), -1.0, 1.0))
            rx = float(state[X] - p.lr * np.cos(psi))
            if rx <= sp.x - p.lr + 2.0 * self.radius * np.sin(theta) + 0.5:
                self.phase = 1
        if self.phase == 1:
            steer = -1.0
            lead = 0.25 * SPEED / self.radius  # heading gained while the wheel swings over
            if ry - self.radius * (1.0 - np.cos(psi + lead)) <= sp.y + CURB_CLEARANCE:
                self.phase = 2
        if self.phase == 2:
            steer = 1.0
            if psi <= 0.02:
                self.phase = 3
        if self.phase == 3:
            dx = float(state[X] - sp.x)
            target_v = -SPEED * np.clip(dx / 1.5, -1.0, 1.0)
            direction = np.sign(target_v) if abs(target_v) > 1e-3 else 1.0
            # heading and lateral correction, sign flipped when reversing
            steer = float(np.clip(direction * (-2.0 * psi - 0.5 * (state[Y] - sp.y)), -1, 1))
            if abs(dx) < 0.3:
                self.phase = 4
        if self.phase == 4:
            target_v = 0.0
            steer = 0.0
            pedal = min(1.0, 5.0 * abs(v))  # brake forwards motion, throttle backwards motion
            return np.array([0.0, pedal if v < 0 else 0.0, pedal if v > 0 else 0.0])
        throttle, brake = self._speed(v, target_v)
        return np.array([steer, throttle, brake])
