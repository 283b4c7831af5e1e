"""The five kinds of assistance of the paper's Section 4 and three ablations of PSN, as decision
rules on Q-values.

Each rule maps the student's proposal (its epsilon-greedy action, or for PSN its Q-values) and
the expert's Q-values Q*(s, .) to the action that is executed; the student learns from the
executed action. Blended and every PSN variant sample from one shared policy,
`server.assist.psn_discrete.SharedPolicy` (Eq. 1; default "mixture_greedy_eps"): blended at
alpha, PSN at alpha' = alpha (1 - phi_zpd(s)). PSN's beam search is the platform's
`server.assist.psn_discrete.psn_discrete_batch` (not a copy). It needs the planning copies of
the environment (`lander_model.LanderBeam`), so its decision is made in `student.py`, which
holds the environments.

The ablations (ABLATIONS) isolate what phi_zpd contributes:
- `psn_w1_0`: PSN with w1 = 0. J is w2 R(tau), so the beam is chosen on task reward alone.
  phi_zpd is still fitted and still tapers alpha' (Algorithm 1, line 13); only Eq. 2 ignores it.
- `psn_phi_shuffled`: PSN whose phi_zpd is replaced, everywhere it is used (alpha' and J), by
  `ShuffledPhi`. At each refit, the estimator's values on the states of that checkpoint's
  evaluation rollouts (the states it was trained on) form a pool. A state s gets the pool value
  at a seeded hash of s's float32 bytes, so each state keeps one value and the marginal
  distribution is that of phi over visited states. The value carries no information about s,
  and neighbouring states get independent values.
- `blended_matched`: blended at the mean alpha' that PSN applied over its training steps (the
  `alpha_mean` column of a PSN row). `study.py` reads it from the PSN student of the same seed
  and episode count in the same results.csv. `StudentConfig.matched_alpha` (`psnlab lunar
  --matched-alpha`) overrides it.

Choices where the paper is silent (documented here and in the study's README section of the
report):
- Bragg & Brunskill (2020), stochastic Q-bumpers: override when dQ = Q*(s, a_exp) - Q*(s, a_stu)
  exceeds `BRAGG_THRESHOLD`, with probability min(1, dQ / BRAGG_SCALE) — proportional to dQ.
- Reddy et al. (2018): the assistant's Q is the expert's Q* (their copilot is trained to maximise
  task reward; with LunarLander's fixed pad the pilot's input carries no goal information, so the
  reward-optimal copilot's Q is Q*). As in their implementation, Q is shifted by its minimum over
  actions so that the tolerance test is meaningful for negative values: keep the pilot's action
  when Q'(s, a_pilot) >= (1 - REDDY_TOLERANCE) * max_a Q'(s, a), Q' = Q - min_a Q.
Calibration against the cached expert (states of 20 random-policy episodes): dQ of a random
action has median 1.3, 90th percentile 7.3, so threshold 1 / scale 10 bumps a random student on
~23 % of steps and a near-expert (30 % random actions) on ~1 %; tolerance 0.5 keeps a random
pilot's action on roughly half of the steps.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from server.assist.psn_discrete import SharedPolicy
from server.assist.psn_discrete import epsilon_greedy_probs as epsilon_greedy_probs  # pi_student
from server.assist.psn_discrete import greedy_probs as greedy_probs  # pi_expert

PAPER_METHODS = ("none", "blended", "bragg", "reddy", "psn")  # Section 4's five
ABLATIONS = ("psn_w1_0", "psn_phi_shuffled", "blended_matched")
METHODS = PAPER_METHODS + ABLATIONS
PSN_METHODS = ("psn", "psn_w1_0", "psn_phi_shuffled")  # plan with the beam
BLENDED_METHODS = ("blended", "blended_matched")  # sample Eq. 1 at a fixed alpha
SHARED_METHODS = PSN_METHODS + BLENDED_METHODS  # sample pi_shared: results.csv names it
ALPHA = 0.1  # paper: "assistance level alpha = 0.1" (blended, and PSN's base alpha)
BRAGG_THRESHOLD = 1.0  # dQ in return units below which the expert never bumps
BRAGG_SCALE = 10.0  # dQ at which the bump becomes certain (probability = dQ / BRAGG_SCALE)
REDDY_TOLERANCE = 0.5  # keep the pilot if it gets half of the Q range above the worst action


def blended_actions(
    q_expert: np.ndarray,
    q_student: np.ndarray,
    epsilon: float,
    rng: np.random.Generator,
    alpha: float = ALPHA,
    pi_shared: SharedPolicy = SharedPolicy(),
) -> np.ndarray:
    """Eq. 1 for a batch of states (N, A) -> (N,): a draw from pi_shared at alpha."""
    return pi_shared.sample(q_expert, q_student, alpha, epsilon, rng)


def blended_action(
    q_expert: np.ndarray,
    q_student: np.ndarray,
    epsilon: float,
    rng: np.random.Generator,
    alpha: float = ALPHA,
    pi_shared: SharedPolicy = SharedPolicy(),
) -> int:
    """Eq. 1 for one state (A,): a draw from pi_shared at alpha."""
    return int(blended_actions(q_expert[None], q_student[None], epsilon, rng, alpha, pi_shared)[0])


class ShuffledPhi:
    """phi_zpd with its information removed (the `psn_phi_shuffled` ablation): a state s gets
    `pool[h(s) mod n]`, where `pool` holds the fitted estimator's values on `states` (a batch of
    visited states) and h is a seeded hash of s's float32 bytes. The hash is a fixed random map
    from states to pool entries, so one state always gets one value, the values have the
    estimator's distribution over the batch, and they are unrelated to where s is."""

    def __init__(self, phi: Callable[[np.ndarray], np.ndarray], states: np.ndarray, seed: int):
        states = np.asarray(states, np.float32)
        if len(states) == 0:
            raise ValueError("ShuffledPhi needs at least one visited state")
        self.pool = np.asarray(phi(states), dtype=float)
        self.seed = int(seed)

    def index(self, states: np.ndarray) -> np.ndarray:
        """The pool entry of each state (N, d) -> (N,)."""
        u = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float32).view(np.uint32)
        h = np.full(
            len(u), (self.seed * 0x9E3779B97F4A7C15 + 0xBF58476D1CE4E5B9) % 2**64, np.uint64
        )
        for col in u.T.astype(np.uint64):  # a multiply-xorshift mix of each 32-bit word
            h ^= col
            h *= np.uint64(0x94D049BB133111EB)
            h ^= h >> np.uint64(31)
        return (h % np.uint64(len(self.pool))).astype(np.int64)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.pool[self.index(states)]


def bragg_override_probability(
    q_expert: np.ndarray,
    a_student: int,
    threshold: float = BRAGG_THRESHOLD,
    scale: float = BRAGG_SCALE,
) -> float:
    """Stochastic Q-bumpers: P(override) = min(1, dQ / scale) if dQ > threshold else 0."""
    q = np.asarray(q_expert, dtype=float)
    dq = float(q.max() - q[a_student])
    if dq <= threshold:
        return 0.0
    return min(1.0, dq / scale)


def bragg_action(
    q_expert: np.ndarray,
    a_student: int,
    rng: np.random.Generator,
    threshold: float = BRAGG_THRESHOLD,
    scale: float = BRAGG_SCALE,
) -> int:
    p = bragg_override_probability(q_expert, a_student, threshold, scale)
    return int(np.argmax(q_expert)) if p > 0 and rng.random() < p else int(a_student)


def reddy_action(q_assistant: np.ndarray, a_pilot: int, tolerance: float = REDDY_TOLERANCE) -> int:
    """Keep the pilot's action when it is within `tolerance` of optimal, else the assistant's."""
    q = np.asarray(q_assistant, dtype=float)
    q = q - q.min()
    if q[a_pilot] >= (1.0 - tolerance) * q.max():
        return int(a_pilot)
    return int(np.argmax(q))
