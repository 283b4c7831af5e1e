"""The parking expert (Section 5.2): pure pursuit towards a start-of-parking goal state during
the approach, then the NMPC (server/control/parking_nmpc.py) for the parking manoeuvre.

The NMPC is queried every `nmpc_every` frames from a process of its own beside the tick
(server/control/nmpc_process.py), warm-started from its previous plan; each tick follows the
latest plan, so a solve that outlasts a tick never delays one. `synchronous=True` solves inline
instead, for deterministic offline evaluation."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.control.nmpc_process import NMPCProcess
from server.control.parking_nmpc import Box, ParkingNMPC, ParkingScene, Plan
from server.control.pid import pedals
from server.control.pure_pursuit import pure_pursuit_steer, steer_command
from server.sim.vehicle import STEER, VX, YAW, X, Y

APPROACH_SPEED = 5.0  # m/s
APPROACH_DECEL = 1.2  # m/s^2: the approach stops at its goal with this deceleration
APPROACH_LOOKAHEAD = 6.0  # m
K_HEADING = 1.5  # steer per rad of heading error
HEADING_SLOW = 0.5  # rad: heading error at which the approach slows to a creep
SPEED_GAIN = 0.8  # pedal per m/s of speed error
PLAN_LEAD = 0.1  # s: follow the plan this far ahead (steering and pedal lag)
DEFAULT_CANDIDATE = 3  # (8.5, 3.5): beside the front parked car, 3.5 m out: the textbook start
OBSTACLE_RANGE = 16.0  # parked cars whose centre is this close to the spot enter the NMPC


def scene_of(task: Any) -> ParkingScene:
    """The NMPC's view of the street: the spot, the nearby parked cars, the curb at y = 0."""
    sp = task.spot
    boxes = tuple(
        Box(b.x, b.y, b.yaw, b.length, b.width)
        for b in task.geometry().boxes
        if b.kind == "parked_car" and np.hypot(b.x - sp.x, b.y - sp.y) < OBSTACLE_RANGE
    )
    curbs = [b for b in task.geometry().boxes if b.kind == "curb" and b.y < sp.y]
    curb_y = max(b.y + b.width / 2 for b in curbs) if curbs else 0.0
    return ParkingScene((sp.x, sp.y, sp.yaw), boxes, (0.0, 1.0), curb_y)


class ParkingExpert:
    """Approach to `goal` (a start-of-parking state), then NMPC to the spot."""

    def __init__(
        self, params: Any, goal: np.ndarray | None = None, synchronous: bool | None = None
    ) -> None:
        self.params = params
        self.goal_state = None if goal is None else np.asarray(goal, float)
        self.synchronous = (
            bool(getattr(params, "nmpc_sync", False)) if synchronous is None else synchronous
        )
        self.nmpc: ParkingNMPC | None = None  # synchronous: solved in the tick's thread
        self.worker: NMPCProcess | None = None  # otherwise: in a process beside it
        self.plan: Plan | None = None
        self.phase = "approach"
        self._tick = 0
        self._spot: tuple[float, float] | None = None

    def reset(self, sim: Any) -> None:
        task = sim.task
        if self.goal_state is None:
            self.goal_state = np.asarray(task.parking_start_candidates[DEFAULT_CANDIDATE], float)
        if self.synchronous:
            if self.nmpc is None:
                self.nmpc = ParkingNMPC(
                    scene_of(task), self.params.nmpc_horizon, self.params.nmpc_dt, sim.params
                )
            self.nmpc.reset()
        elif self.worker is None:  # it builds its problem while the car approaches
            self.worker = NMPCProcess(
                scene_of(task), self.params.nmpc_horizon, self.params.nmpc_dt, sim.params
            )
        else:
            self.worker.reset()
        self.plan = None
        self.phase = "approach"
        self._tick = 0
        self.vehicle = sim.params
        self._spot = (float(task.spot.x), float(task.spot.y))

    def set_goal(self, goal: np.ndarray) -> None:
        self.goal_state = np.asarray(goal, float)

    # -- approach: pure pursuit towards the goal state, stopping there -----------------------

    def _approach(self, s: np.ndarray) -> np.ndarray:
        g = self.goal_state
        assert g is not None
        c, sn = np.cos(g[YAW]), np.sin(g[YAW])
        along = (s[X] - g[X]) * c + (s[Y] - g[Y]) * sn  # < 0 before the goal
        # pursue a point on the goal's heading line, ahead of the car's projection on it
        a = min(along + APPROACH_LOOKAHEAD, 0.0)
        target = np.array([g[X] + a * c, g[Y] + a * sn])
        if -along < 1.0:  # at the goal: aim straight along its heading
            target = np.array([s[X] + APPROACH_LOOKAHEAD * c, s[Y] + APPROACH_LOOKAHEAD * sn])
        # the paper's proportional heading controller on top of pure pursuit: an angled start
        # beside the parked cars needs more lock than the pursuit arc asks for
        herr_s = (g[YAW] - s[YAW] + np.pi) % (2 * np.pi) - np.pi
        steer = float(
            np.clip(pure_pursuit_steer(s, target, self.vehicle) + K_HEADING * herr_s, -1.0, 1.0)
        )
        dist = max(-along, 0.0)
        # creep while the heading is far off the lane: the turn then needs far less road
        herr = abs(herr_s)
        slow = float(np.clip(1.0 - herr / HEADING_SLOW, 0.25, 1.0))
        v_ref = min(APPROACH_SPEED * slow, np.sqrt(2.0 * APPROACH_DECEL * dist))
        throttle, brake = map(float, pedals(SPEED_GAIN * (v_ref - s[VX])))
        if s[VX] < 0.6:  # never let the brake pedal engage reverse during the approach
            brake = 0.0
        return np.array([steer, float(throttle), float(brake)])

    # -- parking: follow the latest NMPC plan --------------------------------------------------

    def _query(self, s: np.ndarray, t: float) -> None:
        x0 = np.array([s[X], s[Y], s[YAW], s[VX]])
        if self.nmpc is not None:
            plan = self.nmpc.solve(x0, float(s[STEER]), t)
            if plan.ok:
                self.plan = plan
        elif self.worker is not None:
            self.worker.submit(x0, float(s[STEER]), t)

    def _follow(self, s: np.ndarray, t: float) -> np.ndarray:
        if self.worker is not None:
            self.plan = self.worker.latest()
        plan = self.plan
        if plan is None:  # no plan yet: stand still (no pedal: the brake would mean reverse)
            return np.array([0.0, 0.0, 0.0 if abs(s[VX]) < 0.6 else 1.0])
        delta, v_ref = plan.at(t + PLAN_LEAD)
        steer = float(steer_command(np.array(delta), np.array(s[VX]), self.vehicle))
        throttle, brake = pedals(SPEED_GAIN * 2.0 * (v_ref - s[VX]))
        return np.array([steer, float(throttle), float(brake)])

    def control(self, sim: Any) -> np.ndarray:
        s = np.asarray(sim.state, float)
        t = float(sim.t)
        if self.nmpc is None and self.worker is None:
            self.reset(sim)
        if self.phase == "approach" and sim.last.outcome.get("phase") == "parking":
            self.phase = "parking"
            self._tick = 0
        if self.phase == "approach":
            return self._approach(s)
        if self._tick % self.params.nmpc_every == 0:
            self._query(s, t)
        self._tick += 1
        return self._follow(s, t)

    def goal(self) -> tuple[float, float] | None:
        """The approach goal, then the spot."""
        if self.phase == "parking":
            return self._spot
        if self.goal_state is None:
            return None
        return float(self.goal_state[X]), float(self.goal_state[Y])

    @property
    def solve_ms(self) -> list[float]:
        return self.worker.solve_ms if self.worker is not None else []

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None
