"""Snapshot / restore of LunarLander for PSN's beam (lander_model.py): how exactly a restored
planning copy reproduces the live environment's next observations, and that planning never
disturbs the live episode."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from server.learners.lunar.lander_model import LanderModel, snapshot


def _episode(seed: int, rng: np.random.Generator) -> tuple[list, list[int], list[float]]:
    env = gym.make("LunarLander-v3")
    obs, _ = env.reset(seed=seed)
    snaps, actions, rewards, done = [snapshot(env, seed, obs)], [], [], False
    while not done:  # a crude policy that both flies and lands / crashes
        a = int(rng.integers(4)) if rng.random() < 0.6 else 0
        obs, r, te, tr, _ = env.step(a)
        snaps.append(snapshot(env, seed, obs))
        actions.append(a)
        rewards.append(float(r))
        done = te or tr
    env.close()
    return snaps, actions, rewards


def test_restored_model_reproduces_the_next_three_observations() -> None:
    rng = np.random.default_rng(0)
    model = LanderModel()
    err: dict[str, list[float]] = {"flight": [], "contact": []}
    reward_err, flags_equal = [], []
    for seed in range(12):
        snaps, actions, rewards = _episode(seed, rng)
        for k in range(0, len(actions), 3):
            kind = (
                "contact"
                if any(s.ground_contact != (False, False) for s in snaps[k : k + 4])
                else "flight"
            )
            snap = snaps[k]
            for j in range(min(3, len(actions) - k)):  # T = 3, as PSN's beam
                snap, obs, r, done = model.step(snap, actions[k + j])
                ref = snaps[k + j + 1].obs
                err[kind].append(float(np.abs(obs[:6] - ref[:6]).max()))
                flags_equal.append(bool(np.array_equal(obs[6:], ref[6:])))
                reward_err.append(abs(r - rewards[k + j]))
                if done:
                    break
    model.close()
    assert len(err["flight"]) > 500 and len(err["contact"]) > 20
    # Measured: flight max 6e-7, contact max 5e-6 (Box2D's solver caches are not restored).
    assert max(err["flight"]) < 1e-5
    assert np.mean(np.array(err["flight"]) == 0) > 0.8  # mostly bit-identical
    assert max(err["contact"]) < 1e-4
    assert all(flags_equal)
    assert max(reward_err) < 1e-2


def test_planning_does_not_disturb_the_live_episode() -> None:
    """A live env interleaved with beam rollouts on the planning copy follows exactly the same
    trajectory as an untouched twin (the snapshot reads; it never writes the live env)."""
    live, twin, model = gym.make("LunarLander-v3"), gym.make("LunarLander-v3"), LanderModel()
    obs, _ = live.reset(seed=5)
    twin.reset(seed=5)
    rng = np.random.default_rng(3)
    for _ in range(150):
        snap = snapshot(live, 5, obs)
        for _ in range(3):  # B = 3 beams of T = 3 random steps
            s = snap
            for _ in range(3):
                s = model.step(s, int(rng.integers(4)))[0]
        a = int(rng.integers(4))
        obs, _, te, tr, _ = live.step(a)
        obs_twin, _, te2, _, _ = twin.step(a)
        np.testing.assert_array_equal(obs, obs_twin)
        if te or tr:
            break
    model.close()


def test_a_snapshot_from_another_episode_brings_its_terrain() -> None:
    model = LanderModel()
    envs = {seed: gym.make("LunarLander-v3") for seed in (1, 2)}
    obs = {seed: env.reset(seed=seed)[0] for seed, env in envs.items()}
    for seed in (1, 2, 1):
        _, o, _, _ = model.step(snapshot(envs[seed], seed, obs[seed]), 0)
        ref: Any = envs[seed].unwrapped  # a LunarLander
        assert model.env.helipad_y == ref.helipad_y
        assert model.env.moon is not None
        assert [tuple(v) for f in model.env.moon.fixtures for v in f.shape.vertices] == [
            tuple(v) for f in ref.moon.fixtures for v in f.shape.vertices
        ]
    model.close()
