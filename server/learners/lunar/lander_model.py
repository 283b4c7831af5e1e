"""Snapshot and restore of LunarLander-v3, so that PSN's beam (Algorithm 1, line 14) can simulate
T steps ahead of the student's state without touching the live episode.

Box2D bodies cannot be deep-copied, so a `LanderSnapshot` holds what the dynamics depend on: the
lander's and both legs' positions, angles, linear and angular velocities and awake flags, the
env's `game_over` / `prev_shaping` / leg `ground_contact` flags, and the state of its random
generator (it draws the engines' dispersion every step). The terrain is not copied: it is fixed by
the episode's reset seed, so the planning copy is reset once with that seed.

`LanderModel` is that planning copy: a second, unwrapped LunarLander into which a snapshot is
written before stepping. What is *not* restored is Box2D's internal solver cache (contact and joint
warm-start impulses, sleep timers); `tests/unit/test_lunar_model.py` measures the consequence.
Measured over 40 random-policy episodes, 3-step predictions from a restored state: in flight
96 % bit-identical, max error 6e-7 (p99 9e-8) in the 6 continuous observations; with a leg on the
ground 83 % identical, max 5e-6; leg-contact flags always equal; rewards within 2e-4.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander

_BODY = tuple[tuple[float, float], float, tuple[float, float], float, bool]


@dataclass(frozen=True)
class LanderSnapshot:
    reset_seed: int
    bodies: tuple[_BODY, _BODY, _BODY]  # lander, left leg, right leg
    ground_contact: tuple[bool, bool]
    game_over: bool
    prev_shaping: float | None
    rng_state: Mapping[str, Any]
    obs: np.ndarray  # the observation of this state (8,)


def _body(b: Any) -> _BODY:
    return (
        (b.position[0], b.position[1]),
        b.angle,
        (b.linearVelocity[0], b.linearVelocity[1]),
        b.angularVelocity,
        b.awake,
    )


def snapshot(env: gym.Env, reset_seed: int, obs: np.ndarray) -> LanderSnapshot:
    """The state of `env` (a LunarLander, wrapped or not) whose episode was reset with
    `reset_seed` and whose latest observation is `obs`."""
    u: LunarLander = env.unwrapped  # type: ignore[assignment]
    return LanderSnapshot(
        reset_seed=reset_seed,
        bodies=(_body(u.lander), _body(u.legs[0]), _body(u.legs[1])),
        ground_contact=(bool(u.legs[0].ground_contact), bool(u.legs[1].ground_contact)),
        game_over=bool(u.game_over),
        prev_shaping=None if u.prev_shaping is None else float(u.prev_shaping),
        rng_state=u.np_random.bit_generator.state,  # a fresh dict on every read
        obs=np.array(obs, dtype=np.float32),
    )


class LanderModel:
    """A planning copy of LunarLander: `step(snapshot, action)` restores the snapshot, takes one
    step and returns `(next_snapshot, obs, reward, done)` — the `step_fn` of
    `server.assist.psn_discrete.psn_discrete_action`."""

    def __init__(self) -> None:
        self.env = LunarLander()
        self._seed: int | None = None
        self._last: LanderSnapshot | None = None  # the state the model is in now

    def restore(self, snap: LanderSnapshot) -> None:
        if snap is self._last:  # stepping on from the state we just produced: nothing to write
            return
        u = self.env
        if snap.reset_seed != self._seed:  # the terrain comes from the reset seed
            u.reset(seed=snap.reset_seed)
            self._seed = snap.reset_seed
        for body, (pos, angle, vel, ang_vel, awake) in zip(
            (u.lander, u.legs[0], u.legs[1]), snap.bodies, strict=True
        ):
            body.transform = (pos, angle)
            body.linearVelocity = vel
            body.angularVelocity = ang_vel
            body.awake = awake
        # Moving bodies by hand does not create Box2D contacts until after the next step's solve,
        # so the lander would sink into the ground for one step: create them now. (Not Collide():
        # the live env's contact flags lag one step behind the geometry, and the step's own
        # Collide() must fire the begin/end events that set them.)
        u.world.contactManager.FindNewContacts()
        u.legs[0].ground_contact, u.legs[1].ground_contact = snap.ground_contact
        u.game_over = snap.game_over
        u.prev_shaping = snap.prev_shaping  # type: ignore[assignment]  # gymnasium types it None
        u.np_random.bit_generator.state = snap.rng_state
        self._last = snap

    def step(
        self, snap: LanderSnapshot, action: int
    ) -> tuple[LanderSnapshot, np.ndarray, float, bool]:
        self.restore(snap)
        obs, reward, terminated, _, _ = self.env.step(int(action))
        nxt = snapshot(self.env, snap.reset_seed, obs)
        self._last = nxt
        return nxt, obs, float(reward), bool(terminated)

    def close(self) -> None:
        self.env.close()
