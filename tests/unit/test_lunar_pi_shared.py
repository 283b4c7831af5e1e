"""Blended and PSN in LunarLander sample from one shared policy (Eq. 1). PSN evaluates it at
alpha' = alpha (1 - phi_zpd(s)) (Algorithm 1, line 13) and executes a_0(tau*) (Eq. 2).

The behavioural test: with one trajectory of one step (B = T = 1), the beam does not choose, so
PSN's executed action is a draw from its shared policy. Its frequencies must match blended's at
the same alpha, and both must match `SharedPolicy.probs`. The constructed Q-values make the two
forms of `PI_SHARED_FORMS` differ by more than the tolerance, so a PSN that sampled from another
mixture would fail."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from server.assist.psn_discrete import PI_SHARED, DiscretePSNParams, SharedPolicy
from server.learners.lunar import methods
from server.learners.lunar.ddqn import q_network
from server.learners.lunar.student import Student, StudentConfig

Q_STUDENT = np.array([5.0, 0.0, 0.0, 0.0])  # the student's greedy action: 0 (no-op)
Q_EXPERT = np.array([0.0, 0.0, 5.0, 0.0])  # the expert's: 2 (main engine)
EPSILON = 0.2
CFG = StudentConfig(
    episodes=1,
    n_envs=4,
    eval_episodes=1,
    final_eval_episodes=1,
    psn=DiscretePSNParams(alpha=0.5, beam=1, horizon=1),  # no choice: a draw from pi_shared
)


def _student(method: str, cfg: StudentConfig = CFG) -> Student:
    s = Student(method, 0, q_network(), cfg)
    s.q_student = lambda o: np.tile(Q_STUDENT, (len(o), 1))
    s.q_expert = lambda o: np.tile(Q_EXPERT, (len(o), 1))
    for k, slot in enumerate(s.slots):
        slot.reset(100 + k)
    return s


def _frequencies(s: Student, draws: int) -> np.ndarray:
    picks = np.concatenate(
        [s.choose(s.slots, EPSILON, assisted=True) for _ in range(draws // len(s.slots))]
    )
    return np.bincount(picks, minlength=4) / len(picks)


def test_blended_and_every_psn_variant_call_the_one_shared_policy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[tuple[str, str]] = []
    original = SharedPolicy.probs
    current = {"method": ""}

    def spy(self: SharedPolicy, *args: object, **kwargs: object) -> np.ndarray:
        calls.append((current["method"], self.name))
        return original(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(SharedPolicy, "probs", spy)
    cfg = replace(CFG, matched_alpha=0.07)
    for method in methods.SHARED_METHODS:
        current["method"] = method
        s = _student(method, cfg)
        s.choose(s.slots, EPSILON, assisted=True)
        s.close()
    used = {m for m, _ in calls}
    assert used == set(methods.SHARED_METHODS)  # none of them samples around SharedPolicy
    assert {name for _, name in calls} == {PI_SHARED}  # and all sample the same form


def test_psn_samples_pi_shared_at_alpha_prime_as_blended_does_at_alpha() -> None:
    phi = 0.2
    a_prime = CFG.psn.alpha * (1 - phi)  # Algorithm 1, line 13: 0.4
    psn = _student("psn")
    psn.phi = lambda states: np.full(len(states), phi)
    blended = _student("blended", replace(CFG, alpha=a_prime))
    f_psn, f_blended = _frequencies(psn, 4000), _frequencies(blended, 4000)
    psn.close()
    blended.close()
    expected = SharedPolicy().probs(Q_EXPERT[None], Q_STUDENT[None], a_prime, EPSILON)[0]
    np.testing.assert_allclose(expected, [0.51, 0.03, 0.43, 0.03])  # 0.4 greedy + 0.6 eps-greedy
    np.testing.assert_allclose(f_psn, expected, atol=0.03)
    np.testing.assert_allclose(f_blended, expected, atol=0.03)
    np.testing.assert_allclose(f_psn, f_blended, atol=0.04)
    # the other form differs by more than the tolerance: this test tells the forms apart
    other = SharedPolicy("mixture_softmax").probs(Q_EXPERT[None], Q_STUDENT[None], a_prime, 0.0)
    assert np.abs(other[0] - expected).max() > 0.08


def test_shared_policy_forms_and_vectorised_alpha() -> None:
    q_e = np.stack([Q_EXPERT, Q_EXPERT])
    q_s = np.stack([Q_STUDENT, Q_STUDENT])
    p = SharedPolicy().probs(q_e, q_s, np.array([0.0, 1.0]), 0.0)  # one alpha per row
    np.testing.assert_allclose(p, [[1, 0, 0, 0], [0, 0, 1, 0]])
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    rng = np.random.default_rng(0)
    draws = SharedPolicy().sample(
        np.tile(Q_EXPERT, (20_000, 1)), np.tile(Q_STUDENT, (20_000, 1)), 0.1, EPSILON, rng
    )
    f = np.bincount(draws, minlength=4) / len(draws)
    np.testing.assert_allclose(
        f, 0.1 * np.array([0, 0, 1, 0]) + 0.9 * np.array([0.85, 0.05, 0.05, 0.05]), atol=0.01
    )
    with pytest.raises(ValueError, match="unknown pi_shared"):
        SharedPolicy("boltzmann")
