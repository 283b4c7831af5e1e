"""Snapshot and restore of LunarLander-v3, so that PSN's beam (Algorithm 1, line 14) can simulate
T steps ahead of the student's state without touching the live episode.

Box2D bodies cannot be deep-copied, so a `LanderSnapshot` holds what the dynamics depend on: the
lander's and both legs' positions, angles, linear and angular velocities and awake flags, the
env's `game_over` / `prev_shaping` / leg `ground_contact` flags, and the state of its random
generator (it draws the engines' dispersion every step). The terrain is not copied: it is fixed by
the episode's reset seed, so the planning copy is reset once with that seed.

`LanderModel` is that planning copy: a second, unwrapped LunarLander into which a snapshot is
written before stepping. `LanderBeam` holds B planning copies per live environment and is the
`BeamSim` of `server.assist.psn_discrete.psn_discrete_batch`: it steps all the beams of all
running episodes in lockstep, and steps the trajectories that share a prefix of actions once
(see its docstring). A copy stays with one live environment, so its terrain is rebuilt only
when that environment starts a new episode.

What is *not* restored is Box2D's internal solver cache (contact and joint warm-start impulses,
sleep timers); `tests/unit/test_lunar_model.py` measures the consequence.
Measured over 40 random-policy episodes, 3-step predictions from a restored state, one copy
restored at every third step: in flight 96 % bit-identical, max error 6e-7 (p99 9e-8) in the 6
continuous observations; with a leg on the ground 83 % identical, max 5e-6; leg-contact flags
always equal; rewards within 2e-4. A copy that was last used far from the state it is restored
to carries stale caches. `tests/unit/test_lunar_beam.py` measures the beam's pattern of use,
against a replay of the live episode: in flight the median error is 2e-7, p95 1e-5 and max 8e-3,
and at a touchdown the prediction can be far off (0.8 in an observation, 16 in reward).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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


class _Actions(gym.spaces.Discrete):
    """LunarLander's four actions with a membership test that costs a comparison: the planning
    copy is only ever stepped with ints drawn by the beam, and gymnasium's own test (an assert in
    every `step`) took an eighth of a planning step."""

    def contains(self, x: Any) -> bool:
        return isinstance(x, int) and 0 <= x < int(self.n)


class LanderModel:
    """A planning copy of LunarLander: `step(snapshot, action)` restores the snapshot, takes one
    step and returns `(next_snapshot, obs, reward, done)` — the `step_fn` of
    `server.assist.psn_discrete.psn_discrete_action`."""

    def __init__(self) -> None:
        self.env = LunarLander()
        self.env.action_space = _Actions(4)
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

    def advance(self, action: int) -> tuple[np.ndarray, float, bool]:
        """One step from the state the model is in now (after `restore` or a step), without
        making a snapshot of the result: `(obs, reward, done)`."""
        obs, reward, terminated, _, _ = self.env.step(int(action))
        self._last = None  # the model is no longer in any snapshot's state
        return obs, float(reward), bool(terminated)

    def close(self) -> None:
        self.env.close()


class LanderBeam:
    """The `BeamSim` of the discrete PSN over planning copies: row m = i * B + b is trajectory b
    of root i. `models` are the copies of the live environments in the order of the roots, B
    per root (one live environment's copies share its terrain). Stepping them never touches a
    live environment.

    Trajectories of one root that have taken the same actions so far are in the same state,
    because the physics and the restored random generator are deterministic. With `dedupe` (the
    default) such rows share one copy and are stepped once. When they take different actions,
    the shared state is snapshotted and restored into a free copy of the same root. A decision
    therefore costs one restore per root, one physics step per distinct action prefix, and one
    snapshot and restore per branching. PSN's beams often share a prefix: pi_shared puts most of
    its mass on one action when epsilon and alpha' are small. `dedupe=False` steps every row on
    its own copy: B restores and B * T steps.

    The two differ only by what a restore leaves out, Box2D's warm-start cache, within the
    bounds measured above (tests/unit/test_lunar_beam.py)."""

    def __init__(self, models: list[LanderModel], dedupe: bool = True) -> None:
        self.models = models
        self.dedupe = dedupe
        self.beam = 0
        self.holder = np.zeros(0, np.int64)  # row -> the copy that holds its state
        self.obs = np.zeros((0, 8), np.float32)  # row -> its latest observation
        self.roots: list[LanderSnapshot] = []
        self.physics_steps = 0  # counted for tests and benchmarks

    def reset(self, roots: Sequence[LanderSnapshot], beam: int) -> None:
        m = len(roots) * beam
        if m != len(self.models):
            raise ValueError(f"{len(roots)} roots x {beam} trajectories, {len(self.models)} copies")
        self.beam, self.roots = beam, list(roots)
        self.obs = np.repeat(np.stack([r.obs for r in roots]), beam, axis=0)
        if not self.dedupe:
            for k in range(m):
                self.models[k].restore(roots[k // beam])
            self.holder = np.arange(m)
            return
        for i, root in enumerate(roots):  # one copy per root holds the state of all its rows
            self.models[i * beam].restore(root)
        self.holder = np.repeat(np.arange(len(roots)) * beam, beam)

    def step(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = len(self.models)
        obs = np.zeros((m, 8), np.float32)
        rew, done = np.zeros(m), np.zeros(m, dtype=bool)
        rows = np.flatnonzero(active).tolist()
        if not self.dedupe:
            for k in rows:
                obs[k], rew[k], done[k] = self.models[k].advance(int(actions[k]))
                self.physics_steps += 1
            return obs, rew, done
        acts = [int(a) for a in actions]
        groups: dict[tuple[int, int], list[int]] = {}  # (holder, action) -> rows
        for k in rows:
            groups.setdefault((int(self.holder[k]), acts[k]), []).append(k)
        for i in range(len(self.roots)):
            own = range(i * self.beam, (i + 1) * self.beam)
            keys = [g for g in groups if g[0] in own]
            if not keys:
                continue
            kept = {h for h, _ in keys}  # each holder carries on with its first action
            free = [c for c in own if c not in kept]
            seen: set[int] = set()
            branches: list[tuple[tuple[int, int], int]] = []
            for key in keys:
                h = key[0]
                if h in seen:  # a branch: needs a copy of h's state before h moves on
                    branches.append((key, free.pop()))
                else:
                    seen.add(h)
            snaps: dict[int, LanderSnapshot] = {}  # taken before any copy of the root moves
            for key, copy in branches:
                h = key[0]
                if h not in snaps:
                    row = groups[key][0]  # its latest observation is h's
                    snaps[h] = snapshot(self.models[h].env, self.roots[i].reset_seed, self.obs[row])
                self.models[copy].restore(snaps[h])
            targets = {key: key[0] for key in keys}
            targets.update({key: copy for key, copy in branches})
            for key, c in targets.items():
                o, r, d = self.models[c].advance(key[1])
                self.physics_steps += 1
                for k in groups[key]:
                    obs[k], rew[k], done[k] = o, r, d
                    self.holder[k] = c
        self.obs = np.where(np.asarray(active)[:, None], obs, self.obs)
        return obs, rew, done
