"""One participant's simulation: our vehicle model, the task's pybullet world, a fixed tick.

Per tick: clamp the control, integrate the vehicle (server/sim/vehicle.py), sweep the car's centre
with a pybullet ray (no tunnelling at any speed), then ask pybullet for the body's contacts and
resolve them (push out along the contact normal; remove the velocity into the obstacle with a
little restitution, and Coulomb-scrub the tangential speed), then let the task update its progress.

Batch rollouts (`rollout`, `rollout_open_loop`) never touch pybullet: they integrate the same
vehicle kernel and test collisions geometrically (server/sim/collision.py) against the same shapes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numba import njit

from server.sim import vehicle
from server.sim.geometry import WorldGeometry
from server.sim.vehicle import VX, VY, YAW, YAW_RATE, VehicleParams, X, Y
from server.sim.world import open_world

RESTITUTION = 0.2  # share of the normal speed returned by a barrier
WALL_FRICTION = 0.5  # Coulomb coefficient scrubbing tangential speed per unit normal impulse
PUSH_MARGIN = 0.01  # push-out beyond the penetration depth, inside CONTACT_SLOP [m]


class Task(Protocol):
    """What `Simulation` needs from a task (RacingTask, ParkingTask)."""

    name: str
    params: VehicleParams
    time_limit: float

    def geometry(self) -> WorldGeometry: ...
    def initial_state(
        self, rng: np.random.Generator, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, Any]: ...
    def update(
        self, progress: Any, s0: np.ndarray, s1: np.ndarray, tick: int, dt: float
    ) -> tuple[dict[str, Any], bool]: ...
    def copy_progress(self, progress: Any) -> Any: ...
    def rollout_checker(
        self, state: np.ndarray, progress: Any, batch: int
    ) -> Callable[[np.ndarray, np.ndarray], None]: ...


@dataclass(frozen=True)
class StepInfo:
    state: np.ndarray  # (7,)
    tick: int
    t: float
    collision: bool  # a collision began this tick (an onset)
    in_contact: bool
    collisions: int  # onsets so far
    done: bool
    outcome: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Snapshot:
    """The whole simulation state; the static pybullet world needs no saving because the ego
    body is re-placed from `state` on every query."""

    state: np.ndarray
    tick: int
    collisions: int
    in_contact: bool
    done: bool
    progress: Any
    rng_state: Mapping[str, Any]


@dataclass(frozen=True)
class Rollout:
    states: np.ndarray  # (B, T+1, 7), states[:, 0] is the current state
    controls: np.ndarray  # (B, T, 3) clamped
    collided: np.ndarray  # (B, T) bool: candidate has collided at or before tick k; a collided
    # candidate is held at its last collision-free pose with zero speed from then on


@njit(cache=True)
def _hold_collided(cur: np.ndarray, nxt: np.ndarray, hit: np.ndarray, dead: np.ndarray) -> None:
    """A candidate that collides is held at its last collision-free pose, stopped."""
    for i in range(cur.shape[0]):
        if dead[i] or hit[i]:
            for j in range(7):
                nxt[i, j] = cur[i, j]
            if not dead[i]:
                nxt[i, VX] = 0.0
                nxt[i, VY] = 0.0
                nxt[i, YAW_RATE] = 0.0
            dead[i] = True


class Simulation:
    """A task's simulation at a fixed tick `dt` (60 Hz by default)."""

    def __init__(self, task: Task, seed: int = 0, dt: float = 1.0 / 60.0) -> None:
        if not dt > 0:
            raise ValueError("dt must be positive")
        self.task = task
        self.dt = float(dt)
        self.params = task.params
        self.world = open_world(task.geometry())
        self._pv = vehicle._param_cache(self.params)
        self._u = np.zeros((1, 3))
        self._s = np.zeros((1, 7))
        self._seed = seed
        self.episode_seed = seed  # the seed of the latest reset that gave one
        self.rng = np.random.default_rng(seed)
        self.reset(seed)

    # -- live simulation ----------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> StepInfo:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.episode_seed = seed
        self.state, self.progress = self.task.initial_state(self.rng, options)
        self.state = np.asarray(self.state, dtype=np.float64).copy()
        self.tick = 0
        self.collisions = 0
        self.in_contact = False
        self.done = False
        outcome, _ = self.task.update(self.progress, self.state, self.state, 0, self.dt)
        self._last = StepInfo(self.state.copy(), 0, 0.0, False, False, 0, False, outcome)
        return self._last

    @property
    def t(self) -> float:
        return self.tick * self.dt

    def step(self, control: np.ndarray) -> StepInfo:
        """Advance one tick. After the task is done the state is frozen and `done` stays True."""
        if self.done:
            return self._last
        u = np.asarray(control, dtype=np.float64)
        if u.shape != (3,):
            raise ValueError(f"control must be (steer, throttle, brake), got shape {u.shape}")
        self._u[0] = u
        vehicle._clamp_rows(self._u, self._u)
        s0 = self.state
        self._s[0] = s0
        vehicle.step_rows(self._s, self._u, self._pv, self.dt, self._s)  # one vehicle.step
        s1 = self._s[0].copy()
        s1, penetrating, near = self._resolve(s0, s1)
        # an onset needs a real penetration; the contact lasts until the car is CONTACT_SLOP
        # clear of every obstacle, so a bounce against the same wall is not a new collision
        touching = penetrating or (self.in_contact and near)
        onset = penetrating and not self.in_contact
        self.collisions += int(onset)
        self.in_contact = touching
        self.tick += 1
        s1.flags.writeable = False  # shared with StepInfo; the sim never edits it in place
        self.state = s1
        outcome, done = self.task.update(self.progress, s0, s1, self.tick, self.dt)
        self.done = self.done or done
        self._last = StepInfo(
            s1, self.tick, self.tick * self.dt, onset, touching, self.collisions, self.done, outcome
        )
        return self._last

    @property
    def last(self) -> StepInfo:
        return self._last

    def _resolve(self, s0: np.ndarray, s1: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        """Sweep and push out; returns the new state, whether the body penetrated an obstacle,
        and whether one is within CONTACT_SLOP."""
        # sweep: if the centre's path crosses an obstacle face, stop the centre before it
        hit = self.world.ray((s0[X], s0[Y]), (s1[X], s1[Y]))
        swept = hit is not None
        if hit is not None:
            frac = max(hit[0] - 0.02, 0.0)
            s1[X] = s0[X] + frac * (s1[X] - s0[X])
            s1[Y] = s0[Y] + frac * (s1[Y] - s0[Y])
        contacts = self.world.contacts(s1[X], s1[Y], s1[YAW])
        if not contacts and not swept:
            return s1, False, False
        penetrated = swept
        for _ in range(4):  # push out; a corner in two walls needs more than one pass
            deepest = max(contacts, key=lambda c: c.depth) if contacts else None
            if deepest is None or deepest.depth <= 0.0:
                break
            penetrated = True
            nx, ny = deepest.normal
            s1[X] += nx * (deepest.depth + PUSH_MARGIN)
            s1[Y] += ny * (deepest.depth + PUSH_MARGIN)
            self._bounce(s1, nx, ny)
            contacts = self.world.contacts(s1[X], s1[Y], s1[YAW])
        if swept and hit is not None:
            self._bounce(s1, hit[2][0], hit[2][1])
        return s1, penetrated, True

    @staticmethod
    def _bounce(s: np.ndarray, nx: float, ny: float) -> None:
        """Remove the velocity into the obstacle (normal n points to the car), keep RESTITUTION
        of it, and scrub the tangential speed by WALL_FRICTION times the normal impulse."""
        c, sn = np.cos(s[YAW]), np.sin(s[YAW])
        vwx = s[VX] * c - s[VY] * sn
        vwy = s[VX] * sn + s[VY] * c
        vn = vwx * nx + vwy * ny
        if vn >= 0.0:
            return
        tx, ty = -ny, nx
        vt = vwx * tx + vwy * ty
        dvn = -(1.0 + RESTITUTION) * vn
        vt = np.sign(vt) * max(abs(vt) - WALL_FRICTION * dvn, 0.0)
        vn = -RESTITUTION * vn
        vwx, vwy = vn * nx + vt * tx, vn * ny + vt * ty
        s[VX] = vwx * c + vwy * sn
        s[VY] = -vwx * sn + vwy * c
        s[YAW_RATE] *= 0.5

    # -- snapshots ----------------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        return Snapshot(
            self.state.copy(),
            self.tick,
            self.collisions,
            self.in_contact,
            self.done,
            self.task.copy_progress(self.progress),
            self.rng.bit_generator.state,
        )

    def restore(self, snap: Snapshot) -> None:
        self.state = snap.state.copy()
        self.tick = snap.tick
        self.collisions = snap.collisions
        self.in_contact = snap.in_contact
        self.done = snap.done
        self.progress = self.task.copy_progress(snap.progress)
        self.rng.bit_generator.state = snap.rng_state

    # -- batch rollouts (never touch the live world) ------------------------------------------

    def rollout(
        self, controller: Callable[[np.ndarray, int], np.ndarray], horizon: int, batch: int
    ) -> Rollout:
        """Closed loop: controls_k = controller(states_k (B, 7), k) for k < horizon."""
        return self._rollout(controller, horizon, batch, clamp=True)

    def rollout_open_loop(self, controls: np.ndarray) -> Rollout:
        """Open loop: the given controls (B, T, 3)."""
        u = vehicle.clamp_control(np.asarray(controls, dtype=np.float64))
        if u.ndim != 3:
            raise ValueError(f"controls must be (B, T, 3), got {u.shape}")
        return self._rollout(lambda _states, k: u[:, k], u.shape[1], u.shape[0], clamp=False)

    def _rollout(
        self,
        controller: Callable[[np.ndarray, int], np.ndarray],
        horizon: int,
        batch: int,
        clamp: bool,
    ) -> Rollout:
        if horizon < 1 or batch < 1:
            raise ValueError("horizon and batch must be >= 1")
        # time-major buffers so that each tick's slice is contiguous for the compiled kernels
        states = np.empty((horizon + 1, batch, 7))
        controls = np.empty((horizon, batch, 3))
        collided = np.zeros((horizon, batch), dtype=bool)
        cur = np.repeat(self.state[None, :], batch, axis=0)
        nxt = np.empty_like(cur)
        states[0] = cur
        check = self.task.rollout_checker(self.state, self.progress, batch)
        hit = np.zeros(batch, dtype=bool)
        dead = np.zeros(batch, dtype=bool)
        pv = vehicle._param_cache(self.params)
        dt = self.dt
        for k in range(horizon):
            u = controller(cur, k)
            if clamp:
                u = vehicle.clamp_control(np.asarray(u, dtype=np.float64).reshape(batch, 3))
            controls[k] = u
            vehicle.step_rows(cur, controls[k], pv, dt, nxt)
            check(nxt, hit)
            _hold_collided(cur, nxt, hit, dead)
            collided[k] = dead
            states[k + 1] = nxt
            cur, nxt = nxt, cur
        return Rollout(
            np.ascontiguousarray(states.transpose(1, 0, 2)),
            np.ascontiguousarray(controls.transpose(1, 0, 2)),
            np.ascontiguousarray(collided.T),
        )

    def close(self) -> None:
        self.world.close()
