"""Blended shared autonomy, the paper's Eq. 1:
pi_shared(a|s) = alpha * pi_expert(a|s) + (1 - alpha) * pi_student(a|s),  alpha in [0, 1]."""

from __future__ import annotations

import numpy as np


def blend_continuous(user: np.ndarray, expert: np.ndarray, alpha: float | np.ndarray) -> np.ndarray:
    """Eq. 1 for continuous controls: the convex combination of the two controls.

    `alpha` may be a scalar or broadcast over a batch (shape (B, 1) for controls (B, 3))."""
    # a Python float is clipped in Python: np.clip of a scalar costs ~8 us, every tick
    a = min(max(alpha, 0.0), 1.0) if isinstance(alpha, float | int) else np.clip(alpha, 0.0, 1.0)
    return a * np.asarray(expert, dtype=float) + (1.0 - a) * np.asarray(user, dtype=float)


def mixture_probs(p_expert: np.ndarray, p_student: np.ndarray, alpha: float) -> np.ndarray:
    """Eq. 1 for discrete actions: the mixture distribution over actions."""
    a = float(np.clip(alpha, 0.0, 1.0))
    p = a * np.asarray(p_expert, dtype=float) + (1.0 - a) * np.asarray(p_student, dtype=float)
    return p / p.sum(axis=-1, keepdims=True)


def sample_mixture(
    p_expert: np.ndarray, p_student: np.ndarray, alpha: float, rng: np.random.Generator
) -> int:
    """Draw one discrete action from the Eq. 1 mixture."""
    p = mixture_probs(p_expert, p_student, alpha)
    return int(rng.choice(p.shape[-1], p=p))
