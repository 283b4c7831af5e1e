"""The five kinds of assistance of the paper's Section 4, as decision rules on Q-values.

Each rule maps the student's proposal (its epsilon-greedy action, or for PSN its Q-values) and
the expert's Q-values Q*(s, .) to the action that is executed; the student learns from the
executed action. PSN's beam search is the platform's `server.assist.psn_discrete` (not a copy);
it needs the planning copy of the environment (`lander_model.LanderModel`), so its decision is
made in `student.py`, which holds the environment.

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

import numpy as np

from server.assist.blending import sample_mixture

METHODS = ("none", "blended", "bragg", "reddy", "psn")
ALPHA = 0.1  # paper: "assistance level alpha = 0.1" (blended, and PSN's base alpha)
BRAGG_THRESHOLD = 1.0  # dQ in return units below which the expert never bumps
BRAGG_SCALE = 10.0  # dQ at which the bump becomes certain (probability = dQ / BRAGG_SCALE)
REDDY_TOLERANCE = 0.5  # keep the pilot if it gets half of the Q range above the worst action


def epsilon_greedy_probs(q: np.ndarray, epsilon: float) -> np.ndarray:
    """pi_student(a|s) of a DQN student: epsilon spread uniformly, the rest on argmax Q."""
    q = np.asarray(q, dtype=float)
    p = np.full(q.shape[-1], epsilon / q.shape[-1])
    p[int(np.argmax(q))] += 1.0 - epsilon
    return p


def greedy_probs(q: np.ndarray) -> np.ndarray:
    """pi_expert(a|s): all mass on argmax Q*."""
    return epsilon_greedy_probs(q, 0.0)


def blended_action(
    q_expert: np.ndarray,
    q_student: np.ndarray,
    epsilon: float,
    rng: np.random.Generator,
    alpha: float = ALPHA,
) -> int:
    """Eq. 1: sample from alpha * pi_expert + (1 - alpha) * pi_student (the platform's mixture)."""
    return sample_mixture(
        greedy_probs(q_expert), epsilon_greedy_probs(q_student, epsilon), alpha, rng
    )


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
