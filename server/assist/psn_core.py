"""The task-agnostic core of Proximal State Nudging (Section 3, Algorithm 1, Eq. 2).

Task adapters (racing, parking, discrete LunarLander) generate the beam; these functions say how
it is scored and chosen, so that every adapter shares one implementation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BeamRecord:
    """One PSN decision (Eq. 2) as the people who study it need it: per candidate of the beam,
    the mean learnability of its states, its task reward R as scored, and J; the choice (an
    index into the beam); and the alpha' in effect. `goals` are the candidates' goals (x, y)
    where the task has them; `ids` say which candidate each is (racing: the expert lap;
    parking: the approach cell), so that choices can be counted across decisions."""

    phi_mean: tuple[float, ...]
    reward: tuple[float, ...]
    j: tuple[float, ...]
    chosen: int
    alpha: float
    goals: tuple[tuple[float, float], ...] | None = None
    ids: tuple[int, ...] | None = None

    @classmethod
    def of(
        cls,
        phi_states: np.ndarray,
        rewards: np.ndarray,
        j: np.ndarray,
        chosen: int,
        alpha: float,
        goals: np.ndarray | None = None,
        ids: np.ndarray | list[int] | None = None,
    ) -> BeamRecord:
        return cls(
            tuple(float(v) for v in np.asarray(phi_states, float).mean(axis=1)),
            tuple(float(v) for v in np.asarray(rewards, float)),
            tuple(float(v) for v in np.asarray(j, float)),
            int(chosen),
            float(alpha),
            None if goals is None else tuple((float(g[0]), float(g[1])) for g in goals),
            None if ids is None else tuple(int(i) for i in ids),
        )

    @property
    def chosen_id(self) -> int:
        return self.chosen if self.ids is None else self.ids[self.chosen]

    def to_dict(self) -> dict[str, object]:
        return {
            "phi_mean": list(self.phi_mean),
            "reward": list(self.reward),
            "j": list(self.j),
            "chosen": self.chosen,
            "alpha": self.alpha,
            "goals": None if self.goals is None else [list(g) for g in self.goals],
            "ids": None if self.ids is None else list(self.ids),
        }


def adaptive_alpha(alpha: float, phi_zpd_s: float | np.ndarray) -> float | np.ndarray:
    """Algorithm 1, line 13: alpha' = alpha * (1 - phi_zpd(s)); less help where s is learnable."""
    if isinstance(phi_zpd_s, float | int):  # once a tick: no numpy call for one number
        return alpha * (1.0 - min(max(phi_zpd_s, 0.0), 1.0))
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
