"""PSN's batched planning copies (`LanderBeam`): B trajectories of N live episodes stepped in
lockstep, with trajectories that share a prefix of actions stepped once (dedupe).

The reference is the truth. A fresh environment replays the live episode's actions from its
reset and then takes the trajectory's actions. A restore does not carry Box2D's warm-start
caches, and dedupe restores again mid-trajectory when two trajectories branch. Measured on 6
episodes (a decision every 7 steps, prefixes shared as PSN's are), error in the 6 continuous
observations:
- in flight, dedupe: median 2e-7, p95 1e-5, max 8e-3; reward p95 4e-4.
- in flight, without dedupe: median 2e-7, p95 8e-6, max 8e-3; reward p95 3e-4.
- with a leg on the ground, both: max 0.8, and a reward off by up to 16 at a touchdown. There
  the planning copy is approximate with or without dedupe."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander

from server.learners.lunar.lander_model import LanderBeam, LanderModel, snapshot

B, T = 3, 3


def _truth(
    seed: int, history: list[int], actions: np.ndarray
) -> list[tuple[np.ndarray, float, bool]]:
    env = LunarLander()
    env.reset(seed=seed)
    for a in history:
        env.step(a)
    out = []
    for a in actions:
        obs, r, done, _, _ = env.step(int(a))
        out.append((obs, float(r), bool(done)))
        if done:
            break
    env.close()
    return out


def _beam_actions(rng: np.random.Generator) -> np.ndarray:
    """B action sequences that share a random prefix, as pi_shared's samples often do."""
    acts = np.tile(rng.integers(0, 4, T), (B, 1))
    for b in range(1, B):
        j = int(rng.integers(0, T + 1))
        acts[b, j:] = rng.integers(0, 4, T - j)
    return acts


def test_the_batched_beam_reproduces_the_true_rollouts() -> None:
    rng = np.random.default_rng(1)
    copies = {d: [LanderModel() for _ in range(2 * B)] for d in (True, False)}
    err: dict[bool, list[float]] = {True: [], False: []}  # in flight
    rew_err: dict[bool, list[float]] = {True: [], False: []}
    steps = {True: 0, False: 0}
    for seed in (200, 201, 202):
        live, history = gym.make("LunarLander-v3"), list[int]()
        obs, _ = live.reset(seed=seed)
        for t in range(140):
            if t % 7 == 0:
                root = snapshot(live, seed, obs)
                # two roots (the same state, as two episodes): rows 0..2 and 3..5
                acts = np.concatenate([_beam_actions(rng), _beam_actions(rng)])
                truth = [_truth(seed, history, acts[m]) for m in range(2 * B)]
                for dedupe in (True, False):
                    beam = LanderBeam(copies[dedupe], dedupe)
                    beam.reset([root, root], B)
                    alive = np.ones(2 * B, dtype=bool)
                    for k in range(T):
                        o, r, done = beam.step(acts[:, k], alive)
                        for m in np.flatnonzero(alive):
                            ref_o, ref_r, ref_done = truth[m][k]
                            if obs[6] or obs[7] or ref_o[6] or ref_o[7]:
                                continue  # a leg on the ground: approximate (docstring)
                            err[dedupe].append(float(np.abs(o[m, :6] - ref_o[:6]).max()))
                            rew_err[dedupe].append(abs(float(r[m]) - ref_r))
                            assert bool(done[m]) == ref_done
                        alive &= ~done
                    steps[dedupe] += beam.physics_steps
            a = int(rng.integers(4)) if rng.random() < 0.3 else 0
            obs, _, te, tr, _ = live.step(a)
            history.append(a)
            if te or tr:
                break
        live.close()
    for dedupe in (True, False):
        assert len(err[dedupe]) > 300
        assert np.median(err[dedupe]) < 1e-6, dedupe
        assert np.quantile(err[dedupe], 0.95) < 5e-5, dedupe
        assert np.quantile(rew_err[dedupe], 0.95) < 2e-3, dedupe
    assert max(err[True]) <= max(err[False]) + 2e-3  # dedupe adds no error of its own size
    assert steps[True] < 0.8 * steps[False]  # shared prefixes are stepped once


def test_identical_trajectories_cost_one_physics_step_each_and_stay_equal() -> None:
    live = gym.make("LunarLander-v3")
    obs, _ = live.reset(seed=9)
    root = snapshot(live, 9, obs)
    beam = LanderBeam([LanderModel() for _ in range(B)])
    beam.reset([root], B)
    alive = np.ones(B, dtype=bool)
    outs = [beam.step(np.full(B, a), alive)[0] for a in (2, 1, 0)]
    assert beam.physics_steps == T  # not B * T
    for o in outs:
        assert (o == o[0]).all()
    # branching at the last step: one more step for the new branch
    beam.reset([root], B)
    beam.step(np.full(B, 2), alive)
    beam.step(np.full(B, 1), alive)
    last, _, _ = beam.step(np.array([0, 3, 0]), alive)
    assert beam.physics_steps == T + T + 1
    assert (last[0] == last[2]).all() and not (last[0] == last[1]).all()


def test_planning_with_the_beam_does_not_disturb_the_live_episode() -> None:
    live, twin = gym.make("LunarLander-v3"), gym.make("LunarLander-v3")
    obs, _ = live.reset(seed=5)
    twin.reset(seed=5)
    beam = LanderBeam([LanderModel() for _ in range(B)])
    rng = np.random.default_rng(3)
    for _ in range(120):
        beam.reset([snapshot(live, 5, obs)], B)
        alive = np.ones(B, dtype=bool)
        for _ in range(T):
            alive &= ~beam.step(rng.integers(0, 4, B), alive)[2]
        a = int(rng.integers(4))
        obs, _, te, tr, _ = live.step(a)
        np.testing.assert_array_equal(obs, twin.step(a)[0])
        if te or tr:
            break
