"""The task-agnostic core of Proximal State Nudging (Section 3, Algorithm 1, Eq. 2).

Task adapters (racing, parking, discrete LunarLander) generate the beam; these functions say how
it is scored and chosen, so that every adapter shares one implementation."""

from __future__ import annotations

import numpy as np


def adaptive_alpha(alpha: float, phi_zpd_s: float | np.ndarray) -> float | np.ndarray:
    """Algorithm 1, line 13: alpha' = alpha * (1 - phi_zpd(s)); less help where s is learnable."""
    phi = np.clip(phi_zpd_s, 0.0, 1.0)
    return alpha * (1.0 - phi)


def score_j(phi_states: np.ndarray, rewards: np.ndarray, w1: float, w2: float) -> np.ndarray:
    """Eq. 2: J(tau) = w1 * (1/T) sum_i phi_zpd(s_i) + w2 * R(tau).

    phi_states: (B, T) learnability of the T states of each of the B beam trajectories.
    rewards:    (B,) task reward R(tau) of each trajectory."""
    phi_states = np.asarray(phi_states, dtype=float)
    return w1 * phi_states.mean(axis=1) + w2 * np.asarray(rewards, dtype=float)


def select_beam(phi_states: np.ndarray, rewards: np.ndarray, w1: float, w2: float) -> int:
    """Eq. 2: tau* in argmax_{tau in B_t(s)} J(tau); ties go to the first candidate."""
    return int(np.argmax(score_j(phi_states, rewards, w1, w2)))


def normalise_rewards(rewards: np.ndarray, how: str = "beam") -> np.ndarray:
    """Make R(tau) commensurate with the phi term of Eq. 2, which lies in [0, 1].

    "beam": min-max over the beam, so the best trajectory scores 1 and the worst 0 (all 0 when
    they tie) — task rewards have arbitrary units, the beam is the only scale at hand.
    "ratio": R / max R for positive rewards (e.g. inverse lengths: the shortest scores 1).
    "none": the raw reward (the caller has already scaled it)."""
    r = np.asarray(rewards, dtype=float)
    if how == "none":
        return r
    if how == "beam":
        span = r.max() - r.min()
        return np.zeros_like(r) if span <= 0 else (r - r.min()) / span
    if how == "ratio":
        if np.any(r < 0):
            raise ValueError("ratio normalisation needs non-negative rewards")
        top = r.max()
        return np.zeros_like(r) if top <= 0 else r / top
    raise ValueError(f"unknown reward normalisation {how!r}: use beam, ratio or none")
