"""Decision rules of the five kinds of assistance and the ablations on constructed Q-values
(Section 4)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from server.assist.psn_discrete import DiscretePSNParams
from server.learners.lunar import methods
from server.learners.lunar.ddqn import q_network
from server.learners.lunar.student import Student, StudentConfig

Q_EXPERT = np.array([10.0, 4.0, 12.0, 11.5])  # best 2; dQ of a_student 0, 1, 3 = 2, 8, 0.5


def frequencies(draw, n: int = 20_000) -> np.ndarray:
    return np.bincount([draw() for _ in range(n)], minlength=4) / n


def test_epsilon_greedy_probs_put_the_rest_on_argmax() -> None:
    p = methods.epsilon_greedy_probs(np.array([1.0, 3.0, 2.0, 0.0]), 0.2)
    np.testing.assert_allclose(p, [0.05, 0.85, 0.05, 0.05])
    np.testing.assert_allclose(methods.greedy_probs(Q_EXPERT), [0, 0, 1, 0])


def test_blended_samples_the_eq1_mixture() -> None:
    rng = np.random.default_rng(0)
    q_student = np.array([5.0, 0.0, 0.0, 0.0])  # greedy student: action 0
    f = frequencies(lambda: methods.blended_action(Q_EXPERT, q_student, 0.2, rng, alpha=0.1))
    expected = 0.1 * np.array([0, 0, 1, 0]) + 0.9 * np.array([0.85, 0.05, 0.05, 0.05])
    np.testing.assert_allclose(f, expected, atol=0.01)
    only_student = frequencies(
        lambda: methods.blended_action(Q_EXPERT, q_student, 0.0, rng, alpha=0.0), 2000
    )
    np.testing.assert_allclose(only_student, [1, 0, 0, 0])


def test_bragg_bumps_only_above_the_threshold_with_probability_proportional_to_dq() -> None:
    p = methods.bragg_override_probability
    assert p(Q_EXPERT, 2, threshold=1.0, scale=10.0) == 0.0  # already the expert's action
    assert p(Q_EXPERT, 3, threshold=1.0, scale=10.0) == 0.0  # dQ 0.5 <= threshold
    assert p(Q_EXPERT, 0, threshold=1.0, scale=10.0) == pytest.approx(0.2)  # dQ 2
    assert p(Q_EXPERT, 1, threshold=1.0, scale=10.0) == pytest.approx(0.8)  # dQ 8
    assert p(Q_EXPERT, 1, threshold=1.0, scale=4.0) == 1.0  # capped
    rng = np.random.default_rng(1)
    f = frequencies(lambda: methods.bragg_action(Q_EXPERT, 1, rng, 1.0, 10.0))
    np.testing.assert_allclose(f, [0, 0.2, 0.8, 0], atol=0.01)  # override goes to argmax Q*
    assert set(frequencies(lambda: methods.bragg_action(Q_EXPERT, 3, rng), 500).nonzero()[0]) == {3}


def test_reddy_keeps_a_near_optimal_pilot_action_even_with_negative_q() -> None:
    q = np.array([-50.0, -30.0, -10.0, -14.0])  # shifted: 0, 20, 40, 36
    assert methods.reddy_action(q, 3, tolerance=0.2) == 3  # 36 >= 0.8 * 40
    assert methods.reddy_action(q, 1, tolerance=0.2) == 2  # 20 < 32: the assistant's argmax
    assert methods.reddy_action(q, 1, tolerance=0.5) == 1  # 20 >= 20
    assert methods.reddy_action(q, 0, tolerance=0.0) == 2
    assert methods.reddy_action(q, 0, tolerance=1.0) == 0  # full tolerance: the pilot rules
    assert methods.reddy_action(np.full(4, -3.0), 1, tolerance=0.0) == 1  # all equal: keep


def _psn_student(alpha: float) -> Student:
    cfg = StudentConfig(
        episodes=1,
        n_envs=1,
        eval_episodes=1,
        final_eval_episodes=1,
        psn=DiscretePSNParams(alpha=alpha),
    )
    s = Student("psn", 0, q_network(), cfg)
    s.q_student = lambda o: np.tile([5.0, 0.0, 0.0, 0.0], (len(o), 1))  # student: no-op
    s.q_expert = lambda o: np.tile([0.0, 0.0, 5.0, 0.0], (len(o), 1))  # expert: main engine
    s.slots[0].reset(123)
    return s


@pytest.mark.parametrize(
    ("alpha", "phi", "expected"),
    [
        (1.0, 0.0, 2),  # alpha' = 1: every beam follows the expert
        (1.0, 1.0, 0),  # phi = 1 tapers alpha' to 0 (Algorithm 1, line 13): the student's action
        (0.0, 0.0, 0),  # no assistance at all
    ],
)
def test_psn_beams_sample_from_the_adaptive_mixture(
    alpha: float, phi: float, expected: int
) -> None:
    torch.manual_seed(0)
    s = _psn_student(alpha)
    s.phi = lambda states: np.full(len(states), phi)
    actions = [int(s.choose(s.slots, 0.0, assisted=True)[0]) for _ in range(20)]  # greedy
    assert actions == [expected] * 20
    s.close()


def test_psn_prefers_the_beam_through_learnable_states() -> None:
    """With the reward left out of the score (w2 = 0), J is the mean phi of the beam's states, so
    PSN picks the first action of a beam that reaches the high-phi states (moving left, which
    in this state only action 1 does). The student explores fully (epsilon = 1) and alpha = 0,
    so pi_shared is uniform over the 4 actions."""
    cfg = StudentConfig(
        episodes=1,
        n_envs=1,
        eval_episodes=1,
        final_eval_episodes=1,
        psn=DiscretePSNParams(alpha=0.0, w1=1.0, w2=0.0, beam=3, horizon=3),
    )
    s = Student("psn", 0, q_network(), cfg)
    s.q_student = lambda o: np.zeros((len(o), 4))  # uniform beams over the 4 actions
    s.q_expert = lambda o: np.zeros((len(o), 4))
    s.slots[0].reset(7)
    vx0 = float(s.slots[0].obs[2])
    s.phi = lambda states: (np.asarray(states)[:, 2] < vx0 - 2e-3).astype(float)  # go left
    picks = [int(s.choose(s.slots, 1.0, assisted=True)[0]) for _ in range(40)]
    counts = np.bincount(picks, minlength=4)
    assert counts[1] >= 15 and counts[1] == counts.max()  # uniform beams alone would give ~10
    s.close()


def test_unknown_method_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown method"):
        Student("copilot", 0, q_network())
    with pytest.raises(ValueError, match="matched_alpha"):
        Student("blended_matched", 0, q_network(), StudentConfig(final_eval_episodes=1))
