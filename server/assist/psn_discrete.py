"""PSN beam search for discrete actions (Section 4, LunarLander: B = 3, T = 3).

Each beam trajectory is sampled from pi_shared(alpha') (Eq. 1) where pi_expert and pi_student are
the softmax of the expert's and the student's Q-values; alpha' = alpha * (1 - phi_zpd(s))
(Algorithm 1, line 13). The trajectory of highest J (Eq. 2) gives the action to execute.

The environment is reached only through `step_fn(snapshot, action) -> (next_snapshot, obs,
reward, done)`, which must not change the live environment (the caller snapshots it)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.assist.blending import mixture_probs
from server.assist.psn_core import adaptive_alpha, normalise_rewards, score_j

StepFn = Callable[[Any, int], tuple[Any, np.ndarray, float, bool]]
QFn = Callable[[np.ndarray], np.ndarray]
PhiFn = Callable[[np.ndarray], np.ndarray]


def softmax(q: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Boltzmann policy of Q-values (numerically stable)."""
    z = np.asarray(q, dtype=float) / max(temperature, 1e-9)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


@dataclass(frozen=True)
class DiscretePSNParams:
    """The paper's values for LunarLander (Section 4) as defaults."""

    alpha: float = 0.1
    beam: int = 3  # B
    horizon: int = 3  # T
    w1: float = 0.5
    w2: float = 0.5
    temperature: float = 1.0  # of the softmax over Q-values
    reward_norm: str = "beam"  # how R(tau) is made commensurate with phi in [0, 1]


@dataclass(frozen=True)
class DiscreteDecision:
    action: int
    alpha: float  # alpha' in effect at s
    phi_zpd: float  # of the current state
    candidate: int  # index of tau* in the beam
    scores: np.ndarray  # J of each trajectory (B,)
    first_actions: np.ndarray  # a_0 of each trajectory (B,)


def psn_discrete_action(
    snapshot: Any,
    obs: np.ndarray,
    step_fn: StepFn,
    q_student: QFn,
    q_expert: QFn,
    phi_zpd: PhiFn,
    rng: np.random.Generator,
    params: DiscretePSNParams = DiscretePSNParams(),
) -> DiscreteDecision:
    """One PSN decision (Algorithm 1, lines 13-18) for the state `obs` held in `snapshot`.

    q_student / q_expert: obs (d,) -> Q-values (A,). phi_zpd: obs (N, d) -> (N,) in [0, 1].
    A trajectory that ends (done) early keeps its last state for the remaining phi terms."""
    if params.beam < 1 or params.horizon < 1:
        raise ValueError("beam and horizon must be at least 1")
    obs = np.asarray(obs, dtype=float)
    phi_s = float(np.asarray(phi_zpd(obs[None, :]))[0])
    a_prime = float(adaptive_alpha(params.alpha, phi_s))
    n_b, n_t = params.beam, params.horizon
    visited = np.empty((n_b, n_t, obs.shape[0]))
    rewards = np.zeros(n_b)
    first = np.empty(n_b, dtype=int)
    for b in range(n_b):
        snap, o, done = snapshot, obs, False
        for t in range(n_t):
            if not done:
                p = mixture_probs(
                    softmax(q_expert(o), params.temperature),
                    softmax(q_student(o), params.temperature),
                    a_prime,
                )
                a = int(rng.choice(p.shape[-1], p=p))
                if t == 0:
                    first[b] = a
                snap, o, r, done = step_fn(snap, a)
                o = np.asarray(o, dtype=float)
                rewards[b] += float(r)
            visited[b, t] = o
    # Eq. 2 scores the states the sampled actions lead to (s_1..s_T): s_0 is shared by the
    # whole beam and would only add a constant.
    phi_states = np.asarray(phi_zpd(visited.reshape(n_b * n_t, -1))).reshape(n_b, n_t)
    j = score_j(phi_states, normalise_rewards(rewards, params.reward_norm), params.w1, params.w2)
    best = int(np.argmax(j))
    return DiscreteDecision(int(first[best]), a_prime, phi_s, best, j, first)
