"""PSN beam search for discrete actions (Section 4, LunarLander: B = 3, T = 3), and the one
shared policy pi_shared that both PSN and blended shared autonomy sample from.

pi_shared (Eq. 1). `SharedPolicy` is the only place the mixture is written. Its default form,
"mixture_greedy_eps", is
    pi_shared(a | s; alpha) = alpha * greedy(Q_expert)(a | s)
                              + (1 - alpha) * eps_greedy(Q_student)(a | s),
that is, the expert's policy (argmax Q*) and the DQN student's own policy (its epsilon-greedy
on Q_s). Blended samples it at alpha (`server.learners.lunar.methods.blended_action`). PSN builds
on it (Section 3.1: "PSN can build upon any existing shared control strategy") at
alpha' = alpha * (1 - phi_zpd(s)) (Algorithm 1, line 13). "mixture_softmax" (a softmax of each
Q at a temperature) is kept as a named option: it is the form the earlier LunarLander results
were made with (docs/lunar.md).

The beam (Algorithm 1, lines 14-19, Eq. 2). From the current state s = s_0, B trajectories of T
actions are sampled from pi_shared(. | s_i; alpha'), where alpha' is fixed at the current
state's value. Each trajectory tau is scored by
    J(tau) = w1 * (1/T) sum_{i=0}^{T-1} phi_zpd(s_i) + w2 * R(tau),
with R(tau) = r_0 + ... + r_{T-1}, the task reward summed over the rollout. The executed action
is a_0(tau*), tau* = argmax_tau J(tau), with ties going to the first trajectory.

Two named options reproduce the earlier definitions; neither is the default:
- `reward_norm="beam"`: min-max normalisation of R over the beam (`psn_core.normalise_rewards`);
- `phi_states="s1..sT"`: the states that the T sampled actions lead to, instead of the states
  they are taken in.
A trajectory that ends early (done) stops collecting reward. Its last state fills the remaining
phi terms.

Batched (`psn_discrete_batch`). The N states of a batch, with B trajectories each, advance in
lockstep. Each of the T steps does one Q evaluation of all N * B rows per network, one vectorised
draw from pi_shared and one `BeamSim.step`; phi_zpd is evaluated twice per batch (the current
states, then every beam state). The environment is reached only through a `BeamSim`, which must
not change the live environments. `psn_discrete_action` is the one-state form over a
`step_fn(snapshot, action) -> (next_snapshot, obs, reward, done)`."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from server.assist.psn_core import adaptive_alpha, normalise_rewards, score_j

StepFn = Callable[[Any, int], tuple[Any, np.ndarray, float, bool]]
QFn = Callable[[np.ndarray], np.ndarray]
PhiFn = Callable[[np.ndarray], np.ndarray]

PI_SHARED = "mixture_greedy_eps"  # the name results.csv gives the default shared policy
PI_SHARED_FORMS = ("mixture_greedy_eps", "mixture_softmax")
PHI_STATES = ("s0..s(T-1)", "s1..sT")  # the paper's Eq. 2 first; the earlier definition second
REWARD_NORMS = ("none", "beam", "ratio")  # psn_core.normalise_rewards; "none": the raw sum


def softmax(q: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Boltzmann policy of Q-values along the last axis (numerically stable)."""
    z = np.asarray(q, dtype=float) / max(temperature, 1e-9)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def epsilon_greedy_probs(q: np.ndarray, epsilon: float) -> np.ndarray:
    """pi_student(a | s) of a DQN student: epsilon spread uniformly over the actions, the rest on
    argmax Q (ties: the first). q has shape (A,) or (N, A)."""
    q = np.asarray(q, dtype=float)
    p = np.full(q.shape, epsilon / q.shape[-1])
    flat = p.reshape(-1, q.shape[-1])
    flat[np.arange(len(flat)), np.argmax(q.reshape(-1, q.shape[-1]), axis=1)] += 1.0 - epsilon
    return p


def greedy_probs(q: np.ndarray) -> np.ndarray:
    """pi_expert(a | s): all mass on argmax Q*."""
    return epsilon_greedy_probs(q, 0.0)


def sample_rows(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action from each row of p (N, A), using one uniform draw per row (inverse CDF)."""
    p = np.atleast_2d(p)
    cdf = np.cumsum(p, axis=1)
    u = rng.random(len(p)) * cdf[:, -1]
    return np.minimum((cdf <= u[:, None]).sum(axis=1), p.shape[1] - 1)


@dataclass(frozen=True)
class SharedPolicy:
    """pi_shared(a | s; alpha) of Eq. 1 for discrete actions. The same object serves blended (at
    alpha) and PSN (at alpha', Algorithm 1, line 13). `name` is the value of results.csv's
    `pi_shared` column."""

    form: str = PI_SHARED
    temperature: float = 1.0  # used by "mixture_softmax" only

    def __post_init__(self) -> None:
        if self.form not in PI_SHARED_FORMS:
            raise ValueError(f"unknown pi_shared {self.form!r}: use {', '.join(PI_SHARED_FORMS)}")

    @property
    def name(self) -> str:
        return self.form

    def components(
        self, q_expert: np.ndarray, q_student: np.ndarray, epsilon: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(pi_expert, pi_student) of Eq. 1, each (N, A) (or (A,) for one state)."""
        if self.form == "mixture_softmax":
            return softmax(q_expert, self.temperature), softmax(q_student, self.temperature)
        return greedy_probs(q_expert), epsilon_greedy_probs(q_student, epsilon)

    def probs(
        self,
        q_expert: np.ndarray,
        q_student: np.ndarray,
        alpha: float | np.ndarray,
        epsilon: float,
    ) -> np.ndarray:
        """Eq. 1: alpha * pi_expert + (1 - alpha) * pi_student. alpha is one number, or one per
        row (N,) (PSN's alpha' differs between states)."""
        p_e, p_s = self.components(q_expert, q_student, epsilon)
        a = np.clip(np.asarray(alpha, dtype=float), 0.0, 1.0)
        if a.ndim == 1:
            a = a[:, None]
        p = a * p_e + (1.0 - a) * p_s
        return p / p.sum(axis=-1, keepdims=True)

    def sample(
        self,
        q_expert: np.ndarray,
        q_student: np.ndarray,
        alpha: float | np.ndarray,
        epsilon: float,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """One action per row drawn from Eq. 1 (N,)."""
        return sample_rows(self.probs(q_expert, q_student, alpha, epsilon), rng)


@dataclass(frozen=True)
class DiscretePSNParams:
    """PSN's parameters, defaulting to the paper's values for LunarLander (Section 4)."""

    alpha: float = 0.1
    beam: int = 3  # B
    horizon: int = 3  # T
    w1: float = 0.5
    w2: float = 0.5
    # R(tau) in Eq. 2: "the task reward", summed over the rollout. "beam" (min-max over the beam)
    # and "ratio" are rescalings (psn_core.normalise_rewards), off by default.
    reward_norm: str = "none"
    # which T states the phi term of Eq. 2 averages: the paper's s_0..s_{T-1} by default
    phi_states: str = PHI_STATES[0]

    def __post_init__(self) -> None:
        if self.beam < 1 or self.horizon < 1:
            raise ValueError("beam and horizon must be at least 1")
        if self.reward_norm not in REWARD_NORMS:
            raise ValueError(f"unknown reward_norm {self.reward_norm!r}: use {REWARD_NORMS}")
        if self.phi_states not in PHI_STATES:
            raise ValueError(f"unknown phi_states {self.phi_states!r}: use {PHI_STATES}")


class BeamSim(Protocol):
    """N * B planning copies of the environment, stepped in lockstep. Row m = i * B + b is
    trajectory b of root i. Stepping must not change the live environments."""

    def reset(self, roots: Sequence[Any], beam: int) -> None:
        """Put every row i * B + b into state roots[i]."""

    def step(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step the rows where `active` (M,) is true by `actions` (M,). Returns obs (M, d),
        reward (M,) and done (M,); inactive rows' values are ignored."""


@dataclass(frozen=True)
class BatchDecision:
    """PSN's decisions for N states, with B trajectories each."""

    actions: np.ndarray  # (N,) a_0(tau*), Eq. 2
    alpha: np.ndarray  # (N,) alpha' in effect at each state
    phi_zpd: np.ndarray  # (N,) of each current state
    candidate: np.ndarray  # (N,) index of tau* in its beam
    scores: np.ndarray  # (N, B) J of each trajectory
    first_actions: np.ndarray  # (N, B) a_0 of each trajectory
    phi_mean: np.ndarray  # (N, B) the phi term of J before w1
    rewards: np.ndarray  # (N, B) R(tau) as scored (after reward_norm)


@dataclass(frozen=True)
class DiscreteDecision:
    action: int
    alpha: float  # alpha' in effect at s
    phi_zpd: float  # of the current state
    candidate: int  # index of tau* in the beam
    scores: np.ndarray  # J of each trajectory (B,)
    first_actions: np.ndarray  # a_0 of each trajectory (B,)


def psn_discrete_batch(
    roots: Sequence[Any],
    obs: np.ndarray,
    sim: BeamSim,
    q_student: QFn,
    q_expert: QFn,
    phi_zpd: PhiFn,
    rng: np.random.Generator,
    params: DiscretePSNParams = DiscretePSNParams(),
    pi_shared: SharedPolicy = SharedPolicy(),
    epsilon: float = 0.0,
) -> BatchDecision:
    """PSN's decision (Algorithm 1, lines 13-19) for N states at once.

    roots: the N states as `sim` snapshots; obs (N, d) their observations. q_student and
    q_expert: obs (M, d) -> Q-values (M, A). phi_zpd: obs (M, d) -> (M,) in [0, 1]. epsilon: the
    student's exploration rate, which pi_student depends on (0 for greedy evaluation)."""
    obs = np.atleast_2d(np.asarray(obs, dtype=np.float32))
    n, d = obs.shape
    n_b, n_t = params.beam, params.horizon
    m = n * n_b
    phi_s = np.asarray(phi_zpd(obs), dtype=float).reshape(n)
    a_prime = np.asarray(adaptive_alpha(params.alpha, phi_s), dtype=float)  # Algorithm 1, l. 13
    a_rows = np.repeat(a_prime, n_b)
    sim.reset(roots, n_b)
    o = np.repeat(obs, n_b, axis=0)
    states = np.empty((m, n_t + 1, d), np.float32)  # s_0 .. s_T of every row
    states[:, 0] = o
    rewards = np.zeros(m)
    alive = np.ones(m, dtype=bool)
    first = np.zeros(m, dtype=np.int64)
    for t in range(n_t):  # Algorithm 1, line 14: B trajectories sampled from pi_shared(alpha')
        if not alive.any():  # every trajectory has ended: their last states fill the rest
            states[:, t + 1 :] = o[:, None]
            break
        a = pi_shared.sample(q_expert(o), q_student(o), a_rows, epsilon, rng)
        if t == 0:
            first = a
        nxt, r, done = sim.step(a, alive)
        rewards += np.where(alive, np.asarray(r, dtype=float), 0.0)
        o = np.where(alive[:, None], np.asarray(nxt, dtype=np.float32), o)
        alive &= ~np.asarray(done, dtype=bool)
        states[:, t + 1] = o
    # Eq. 2's phi term: the mean over s_0 .. s_{T-1} (the paper) or s_1 .. s_T (the earlier form).
    if params.phi_states == PHI_STATES[0]:
        later = states[:, 1:n_t]  # phi(s_0) is phi_s: not evaluated again
        phi_later = np.asarray(phi_zpd(later.reshape(-1, d)), dtype=float).reshape(m, n_t - 1)
        phi_states = np.concatenate([np.repeat(phi_s, n_b)[:, None], phi_later], axis=1)
    else:
        later = states[:, 1:]
        phi_states = np.asarray(phi_zpd(later.reshape(-1, d)), dtype=float).reshape(m, n_t)
    r_beam = rewards.reshape(n, n_b)
    if params.reward_norm != "none":  # a named rescaling, off by default
        r_beam = np.stack([normalise_rewards(row, params.reward_norm) for row in r_beam])
    j = score_j(phi_states, r_beam.reshape(m), params.w1, params.w2).reshape(n, n_b)  # l. 16
    best = np.argmax(j, axis=1)  # line 18: tau* (ties: the first trajectory)
    first_b = first.reshape(n, n_b)
    actions = first_b[np.arange(n), best]  # line 19: a_PSN = a_0(tau*)
    return BatchDecision(
        actions=actions,
        alpha=a_prime,
        phi_zpd=phi_s,
        candidate=best,
        scores=j,
        first_actions=first_b,
        phi_mean=phi_states.mean(axis=1).reshape(n, n_b),
        rewards=r_beam,
    )


class StepFnSim:
    """A `BeamSim` over a one-state `step_fn(snapshot, action) -> (snapshot, obs, reward, done)`:
    each row keeps its own snapshot."""

    def __init__(self, step_fn: StepFn) -> None:
        self.step_fn = step_fn
        self.snaps: list[Any] = []

    def reset(self, roots: Sequence[Any], beam: int) -> None:
        self.snaps = [r for r in roots for _ in range(beam)]

    def step(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out: list[np.ndarray | None] = [None] * len(self.snaps)
        rew, done = np.zeros(len(self.snaps)), np.zeros(len(self.snaps), dtype=bool)
        for k in np.flatnonzero(active):
            self.snaps[k], o, rew[k], done[k] = self.step_fn(self.snaps[k], int(actions[k]))
            out[k] = np.asarray(o, dtype=np.float32)
        d = next(len(o) for o in out if o is not None) if any(o is not None for o in out) else 0
        obs = np.stack([np.zeros(d, np.float32) if o is None else o for o in out])
        return obs, rew, done


def _rowwise(f: QFn) -> QFn:
    return lambda obs: np.stack([np.asarray(f(o), dtype=float) for o in obs])


def psn_discrete_action(
    snapshot: Any,
    obs: np.ndarray,
    step_fn: StepFn,
    q_student: QFn,
    q_expert: QFn,
    phi_zpd: PhiFn,
    rng: np.random.Generator,
    params: DiscretePSNParams = DiscretePSNParams(),
    pi_shared: SharedPolicy = SharedPolicy(),
    epsilon: float = 0.0,
) -> DiscreteDecision:
    """One PSN decision (Algorithm 1, lines 13-19) for the state `obs` held in `snapshot`.

    q_student / q_expert: obs (d,) -> Q-values (A,). phi_zpd: obs (N, d) -> (N,) in [0, 1].
    The same computation as `psn_discrete_batch` with N = 1."""
    dec = psn_discrete_batch(
        [snapshot],
        np.asarray(obs, dtype=np.float32)[None, :],
        StepFnSim(step_fn),
        _rowwise(q_student),
        _rowwise(q_expert),
        phi_zpd,
        rng,
        params,
        pi_shared,
        epsilon,
    )
    return DiscreteDecision(
        int(dec.actions[0]),
        float(dec.alpha[0]),
        float(dec.phi_zpd[0]),
        int(dec.candidate[0]),
        dec.scores[0],
        dec.first_actions[0],
    )
