"""The discrete PSN's score (Eq. 2, Algorithm 1, lines 13-19) on a constructed chain.

J(tau) = w1 * (1/T) sum_{i=0}^{T-1} phi(s_i) + w2 * R(tau), where R is the sum of the T rewards
and the executed action is a_0(tau*). The earlier definitions, min-max rescaling of R over the
beam and phi over s_1..s_T, are named options that are off by default."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from server.assist.psn_core import normalise_rewards
from server.assist.psn_discrete import (
    BatchDecision,
    DiscretePSNParams,
    SharedPolicy,
    psn_discrete_action,
    psn_discrete_batch,
)

REWARD = {0: -1.0, 1: 2.0}  # a step left costs 1, a step right earns 2


class Chain:
    """A BeamSim on a line: action 0 moves left, 1 right; reaching x >= END ends a trajectory.
    Records every row's states and rewards so that tests can recompute J."""

    END = 2.0

    def reset(self, roots: Sequence[float], beam: int) -> None:
        self.x = np.repeat(np.asarray(roots, float), beam)
        self.states = [self.x.copy()]
        self.rewards: list[np.ndarray] = []

    def step(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = np.where(actions == 1, REWARD[1], REWARD[0])
        self.x = np.where(active, self.x + np.where(actions == 1, 1.0, -1.0), self.x)
        self.states.append(self.x.copy())
        self.rewards.append(np.where(active, r, 0.0))
        return self.x[:, None], r, self.x >= self.END


def phi(obs: np.ndarray) -> np.ndarray:
    """Learnable on the left: phi = clip(-x / 4, 0, 1)."""
    return np.clip(-np.asarray(obs)[:, 0] / 4.0, 0.0, 1.0)


def q_uniform(obs: np.ndarray) -> np.ndarray:
    return np.zeros((len(obs), 2))


def _decide(
    roots: list[float], params: DiscretePSNParams, seed: int = 0
) -> tuple[BatchDecision, Chain]:
    sim = Chain()
    dec = psn_discrete_batch(
        roots,
        np.asarray(roots, float)[:, None],
        sim,
        q_uniform,
        q_uniform,
        phi,
        np.random.default_rng(seed),
        params,
        SharedPolicy(),
        epsilon=1.0,  # pi_student uniform: the beam's trajectories vary
    )
    return dec, sim


def _expected(sim: Chain, n: int, b: int, t: int, phi_states: str) -> tuple[np.ndarray, ...]:
    states = np.stack(sim.states, axis=1)  # (M, T + 1) x of s_0 .. s_T
    rewards = np.stack(sim.rewards, axis=1).sum(axis=1)  # (M,) R = sum of the T rewards
    cols = states[:, :t] if phi_states == "s0..s(T-1)" else states[:, 1:]
    phis = phi(cols.reshape(-1, 1)).reshape(n * b, t).mean(axis=1)
    return phis.reshape(n, b), rewards.reshape(n, b)


def test_j_is_the_mean_phi_of_s0_to_sT_minus_1_plus_the_raw_reward_sum() -> None:
    params = DiscretePSNParams(alpha=0.5, beam=4, horizon=3)  # the paper's w1 = w2 = 0.5
    assert params.reward_norm == "none" and params.phi_states == "s0..s(T-1)"
    for seed in range(20):
        dec, sim = _decide([-3.0, 0.0, -1.0], params, seed)
        phi_mean, r = _expected(sim, 3, 4, 3, "s0..s(T-1)")
        np.testing.assert_allclose(dec.phi_mean, phi_mean)
        np.testing.assert_allclose(dec.rewards, r)  # raw: in units of the task's reward
        np.testing.assert_allclose(dec.scores, 0.5 * phi_mean + 0.5 * r)
        best = np.argmax(dec.scores, axis=1)
        np.testing.assert_array_equal(dec.candidate, best)
        np.testing.assert_array_equal(dec.actions, dec.first_actions[np.arange(3), best])
        np.testing.assert_allclose(dec.alpha, 0.5 * (1 - phi(np.array([[-3.0], [0.0], [-1.0]]))))


def test_the_earlier_definitions_are_named_options() -> None:
    params = DiscretePSNParams(beam=4, horizon=3, reward_norm="beam", phi_states="s1..sT")
    for seed in range(10):
        dec, sim = _decide([-2.0, 1.0], params, seed)
        phi_mean, r = _expected(sim, 2, 4, 3, "s1..sT")
        np.testing.assert_allclose(dec.phi_mean, phi_mean)
        scaled = np.stack([normalise_rewards(row, "beam") for row in r])
        np.testing.assert_allclose(dec.rewards, scaled)
        np.testing.assert_allclose(dec.scores, 0.5 * phi_mean + 0.5 * scaled)
    with pytest.raises(ValueError, match="reward_norm"):
        DiscretePSNParams(reward_norm="minmax")
    with pytest.raises(ValueError, match="phi_states"):
        DiscretePSNParams(phi_states="s1..s(T-1)")


def test_the_first_state_counts_towards_phi_and_the_last_does_not() -> None:
    """T = 1: J's phi term is phi(s_0) alone, the same for the whole beam, so the reward
    decides; with the earlier s1..sT it is phi(s_1), and w2 = 0 then picks the left move."""
    dec, _ = _decide([0.0], DiscretePSNParams(beam=6, horizon=1, w1=1.0, w2=0.0), 3)
    np.testing.assert_allclose(dec.phi_mean, 0.0)  # phi(s_0 = 0) = 0 for every trajectory
    earlier = DiscretePSNParams(beam=6, horizon=1, w1=1.0, w2=0.0, phi_states="s1..sT")
    dec, _ = _decide([0.0], earlier, 3)
    assert set(dec.first_actions[0]) == {0, 1}  # both moves in the beam
    assert dec.actions[0] == 0  # phi(-1) = 0.25 > phi(+1) = 0


def test_a_trajectory_that_ends_stops_earning_and_keeps_its_last_state() -> None:
    # from x = 1, a right step reaches END: that trajectory earns 2 once
    for seed in range(10):
        dec, sim = _decide([1.0], DiscretePSNParams(beam=4, horizon=3), seed)
        for b in range(4):
            if dec.first_actions[0, b] == 1:
                assert dec.rewards[0, b] == pytest.approx(REWARD[1])
                assert [s[b] for s in sim.states] == [1.0, 2.0, 2.0, 2.0]


def test_the_one_state_form_is_the_batch_of_one() -> None:
    def step_fn(x: float, a: int) -> tuple[float, np.ndarray, float, bool]:
        nx = x + (1.0 if a == 1 else -1.0)
        return nx, np.array([nx]), REWARD[a], nx >= Chain.END

    params = DiscretePSNParams(beam=3, horizon=3)
    for seed in range(10):
        one = psn_discrete_action(
            -1.0,
            np.array([-1.0]),
            step_fn,
            lambda o: np.zeros(2),
            lambda o: np.zeros(2),
            phi,
            np.random.default_rng(seed),
            params,
            epsilon=1.0,
        )
        batch, _ = _decide([-1.0], params, seed)
        assert one.action == batch.actions[0]
        np.testing.assert_allclose(one.scores, batch.scores[0])
