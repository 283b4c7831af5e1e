"""One Double-DQN student learning LunarLander under one kind of assistance (Section 4; for PSN,
Algorithm 1: shared-control execution, evaluation rollouts, UpdateZPD, UpdatePolicy).

Speed: a student runs `n_envs` episodes at once, so one batched forward pass serves them all;
acting uses numpy views of the networks' weights (no torch call per step), and the Double-DQN
update runs once per `train_every` environment steps. PSN decides for all running episodes at
once (`psn_discrete_batch`). Each episode owns B planning copies (`LanderBeam`), and every beam
step evaluates both Q-networks once over all n_envs * B trajectories.

Blended and the PSN variants sample from one shared policy, `cfg.pi_shared` (Eq. 1). Its name
is the `pi_shared` column of the summary. `alpha_mean` is the mean assistance level over the
training steps: alpha' for PSN, alpha for blended. `beam_choice_rate` (PSN) is the share of
training decisions whose B trajectories did not all start with the same action. In the other
decisions J had nothing to choose.

Per checkpoint (every `eval_every` finished training episodes) the student is evaluated greedily
with and without assistance; PSN refits phi_zpd (the platform's two-model MLP, `MLPZPD`) on those
rollouts, each visited state labelled with the return that followed it (Section 3.2)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
from torch import nn

from server.assist.psn_discrete import DiscretePSNParams, SharedPolicy, psn_discrete_batch
from server.assist.zpd import MLPZPD
from server.learners.lunar import methods
from server.learners.lunar.ddqn import DDQN, ENV_ID, N_ACTIONS, DDQNConfig
from server.learners.lunar.lander_model import LanderBeam, LanderModel, snapshot

QFn = Callable[[np.ndarray], np.ndarray]
PAD_HALF_WIDTH = 0.2  # the helipad spans x in [-0.2, 0.2] in observation units


@dataclass(frozen=True)
class StudentConfig:
    episodes: int = 300  # Section 4: 300 training episodes
    n_envs: int = 4
    eval_every: int = 30  # Section 4: assisted and unassisted rollouts every 30 episodes
    eval_episodes: int = 5  # of each kind per checkpoint
    final_eval_episodes: int = 20  # of each kind at the end
    max_episode_steps: int = 1000  # LunarLander-v3's own limit
    heatmap_at: int = 90  # the paper's phi heatmap: after 90 episodes (t = 3)
    alpha: float = methods.ALPHA
    bragg_threshold: float = methods.BRAGG_THRESHOLD
    bragg_scale: float = methods.BRAGG_SCALE
    reddy_tolerance: float = methods.REDDY_TOLERANCE
    psn: DiscretePSNParams = DiscretePSNParams()  # B = 3, T = 3, w1 = w2 = 0.5, alpha = 0.1
    pi_shared: SharedPolicy = SharedPolicy()  # Eq. 1: blended's and every PSN variant's
    matched_alpha: float | None = None  # blended_matched's alpha (study.py: PSN's alpha_mean)
    beam_dedupe: bool = True  # step PSN's trajectories that share a prefix once (LanderBeam)
    zpd_hidden: int = 16  # Section 4: "a small 3-layer MLP, with hidden layer size 16"
    zpd_epochs: int = 400
    # phi's normalisation (server.assist.zpd.NORMS): Section 4's affine map by default; the
    # earlier results were made with "clipped"
    zpd_norm: str = "affine"
    ddqn: DDQNConfig = DDQNConfig()


def limit_blas_threads(n: int = 1) -> bool:
    """Cap numpy's OpenBLAS at `n` threads in this process; True if it could.

    A student's batched Q evaluations (up to 20 episodes x B trajectories = 60 rows) are large
    enough for OpenBLAS to start its threads. On the shared 2-core machine that made one
    evaluation 20 times slower than on one thread (1.6 ms against 69 us, measured). The
    environment variable OPENBLAS_NUM_THREADS only works before numpy loads, so the library
    numpy loaded is asked directly."""
    import ctypes
    import glob
    import os

    libs = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in glob.glob(os.path.join(libs, "*openblas*")):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(int(n))
                return True
    return False


def numpy_q(net: nn.Sequential) -> QFn:
    """Q(s, .) of a torch MLP through numpy views of its weights (they follow its updates)."""
    layers = [
        (m.weight.detach().numpy(), m.bias.detach().numpy())
        for m in net
        if isinstance(m, nn.Linear)
    ]

    def q(obs: np.ndarray) -> np.ndarray:
        h = np.asarray(obs, np.float32)
        for i, (w, b) in enumerate(layers):
            h = h @ w.T + b
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        return h

    return q


@dataclass
class Episode:
    seed: int
    ret: float
    steps: int
    crashed: bool
    landed: bool
    overrides: int  # steps on which the executed action differed from the student's proposal
    states: np.ndarray  # (steps, 8) the states acted in
    rewards: np.ndarray  # (steps,)


@dataclass
class _Slot:
    """One environment running one episode at a time, with PSN's B planning copies beside it."""

    env: gym.Env
    models: list[LanderModel]
    seed: int = -1
    obs: np.ndarray = field(default_factory=lambda: np.zeros(8, np.float32))
    states: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    overrides: int = 0

    def reset(self, seed: int) -> None:
        self.seed, self.overrides = seed, 0
        self.obs = self.env.reset(seed=seed)[0]
        self.states, self.rewards = [], []


def _outcome(env: gym.Env, obs: np.ndarray, terminated: bool) -> tuple[bool, bool]:
    """(crashed, landed): a crash is the body touching ground or leaving the screen; a landing
    is coming to rest on the pad (|x| <= 0.2) without a crash."""
    u: Any = env.unwrapped  # a LunarLander: game_over and lander are its own
    crashed = bool(terminated and (u.game_over or abs(float(obs[0])) >= 1.0))
    landed = bool(
        terminated and not crashed and not u.lander.awake and abs(float(obs[0])) <= PAD_HALF_WIDTH
    )
    return crashed, landed


class Student:
    """A Double-DQN student and the assistance it learns under."""

    def __init__(
        self, method: str, seed: int, expert: nn.Sequential, cfg: StudentConfig = StudentConfig()
    ) -> None:
        if method not in methods.METHODS:
            raise ValueError(f"unknown method {method!r}; known: {', '.join(methods.METHODS)}")
        if cfg.episodes < 1 or cfg.n_envs < 1 or cfg.eval_every < 1:
            raise ValueError("episodes, n_envs and eval_every must be at least 1")
        self.method, self.seed, self.cfg = method, seed, cfg
        self.agent = DDQN(cfg.ddqn, seed=seed)
        self.rng = np.random.default_rng(seed + 7919)
        self.q_student = numpy_q(self.agent.q)
        self.q_expert = numpy_q(expert)
        self.phi: Callable[[np.ndarray], np.ndarray] = lambda s: np.zeros(len(s))
        self.phi_fitted: MLPZPD | None = None
        psn = method in methods.PSN_METHODS
        if method == "blended_matched" and cfg.matched_alpha is None:
            raise ValueError("blended_matched needs cfg.matched_alpha (PSN's mean alpha')")
        # PSN's parameters for this method: psn_w1_0 drops the phi term of Eq. 2
        self.psn = replace(cfg.psn, w1=0.0) if method == "psn_w1_0" else cfg.psn
        self.alpha = (
            float(cfg.matched_alpha)
            if method == "blended_matched" and cfg.matched_alpha is not None
            else cfg.psn.alpha
            if psn
            else cfg.alpha
        )
        self.alpha_sum, self.alpha_steps = 0.0, 0  # the assistance level of training steps
        self.beam_choices = 0  # training decisions whose beam held more than one first action
        beam = self.psn.beam if psn else 0
        self.slots = [self._slot(beam) for _ in range(cfg.n_envs)]
        self.eval_slots = [
            self._slot(beam) for _ in range(max(cfg.eval_episodes, cfg.final_eval_episodes))
        ]

    def _slot(self, beam: int) -> _Slot:
        env = gym.make(ENV_ID, max_episode_steps=self.cfg.max_episode_steps)
        return _Slot(env, [LanderModel() for _ in range(beam)])

    # -- the assistance: student proposal -> executed action --------------------------------

    def choose(
        self, slots: list[_Slot], epsilon: float, assisted: bool, record: bool = False
    ) -> np.ndarray:
        """The executed actions of `slots`. record: add the assistance level of these steps to
        `alpha_mean` (training steps only)."""
        obs = np.stack([s.obs for s in slots])
        q_s = self.q_student(obs)
        explore = self.rng.random(len(slots)) < epsilon
        proposal = np.where(
            explore, self.rng.integers(0, N_ACTIONS, len(slots)), q_s.argmax(axis=1)
        )
        m = self.method if assisted else "none"
        if m == "none":
            return proposal
        q_e = self.q_expert(obs)
        c = self.cfg
        alpha = np.full(len(slots), self.alpha)
        if m in methods.BLENDED_METHODS:  # Eq. 1 at a fixed alpha, from the shared policy
            out = methods.blended_actions(q_e, q_s, epsilon, self.rng, self.alpha, c.pi_shared)
        elif m in methods.PSN_METHODS:  # Algorithm 1, lines 13-19, for every slot at once
            dec = psn_discrete_batch(
                [snapshot(s.env, s.seed, s.obs) for s in slots],
                obs,
                LanderBeam([model for s in slots for model in s.models], c.beam_dedupe),
                self.q_student,
                self.q_expert,
                self.phi,
                self.rng,
                self.psn,
                c.pi_shared,
                epsilon,
            )
            out, alpha = dec.actions, dec.alpha
            if record:
                first = dec.first_actions
                self.beam_choices += int(np.any(first != first[:, :1], axis=1).sum())
        else:
            out = np.empty(len(slots), np.int64)
            for i in range(len(slots)):
                if m == "bragg":
                    out[i] = methods.bragg_action(
                        q_e[i], int(proposal[i]), self.rng, c.bragg_threshold, c.bragg_scale
                    )
                else:  # reddy
                    out[i] = methods.reddy_action(q_e[i], int(proposal[i]), c.reddy_tolerance)
        if record and m in methods.SHARED_METHODS:
            self.alpha_sum += float(np.sum(alpha))
            self.alpha_steps += len(slots)
        for i, slot in enumerate(slots):
            slot.overrides += int(out[i] != proposal[i])
        return np.asarray(out, np.int64)

    # -- episodes on a set of environments -------------------------------------------------

    def run(
        self,
        slots: list[_Slot],
        seeds: Iterator[int],
        n_episodes: int,
        assisted: bool,
        learn: bool,
        on_episode: Callable[[Episode], None] | None = None,
    ) -> list[Episode]:
        """Run `n_episodes` episodes on `slots` (as many at once as there are slots), acting
        with the student's epsilon (learning) or greedily (evaluation)."""
        done_eps: list[Episode] = []
        active = []
        for slot in slots[:n_episodes]:
            slot.reset(next(seeds))
            active.append(slot)
        started = len(active)
        while active:
            eps = self.agent.epsilon() if learn else 0.0
            actions = self.choose(active, eps, assisted, record=learn)
            obs = np.stack([s.obs for s in active])
            nxt = np.empty_like(obs)
            rew, term = np.empty(len(active), np.float32), np.zeros(len(active), np.float32)
            finished = []
            for i, slot in enumerate(active):
                o, r, te, tr, _ = slot.env.step(int(actions[i]))
                slot.states.append(slot.obs)
                slot.rewards.append(float(r))
                nxt[i], rew[i], term[i] = o, r, te
                slot.obs = o
                if te or tr:
                    finished.append((slot, o, bool(te)))
            if learn:
                self.agent.observe(obs, actions, rew, nxt, term)
            for slot, o, te in finished:
                crashed, landed = _outcome(slot.env, o, te)
                ep = Episode(
                    slot.seed,
                    float(np.sum(slot.rewards)),
                    len(slot.rewards),
                    crashed,
                    landed,
                    slot.overrides,
                    np.asarray(slot.states, np.float32),
                    np.asarray(slot.rewards, np.float32),
                )
                done_eps.append(ep)
                if on_episode:
                    on_episode(ep)
                if started < n_episodes:
                    slot.reset(next(seeds))
                    started += 1
                else:
                    active.remove(slot)
        return done_eps

    def evaluate(self, n: int, seed_base: int) -> tuple[list[Episode], list[Episode]]:
        """Greedy rollouts with and without assistance (the same reset seeds for both)."""
        un = self.run(self.eval_slots, iter(range(seed_base, seed_base + n)), n, False, False)
        if self.method == "none":
            return un, un  # no assistance exists: its assisted rollouts are the unassisted ones
        sa = self.run(self.eval_slots, iter(range(seed_base, seed_base + n)), n, True, False)
        return sa, un

    def update_zpd(self, sa: list[Episode], ua: list[Episode]) -> MLPZPD:
        """UpdateZPD (Algorithm 1): rho_sa, rho_ua fitted to returns-to-go of visited states."""

        def data(eps: list[Episode]) -> tuple[np.ndarray, np.ndarray]:
            states = np.concatenate([e.states for e in eps])
            rtg = np.concatenate([np.cumsum(e.rewards[::-1])[::-1] for e in eps])
            return states, rtg

        xs, rs = data(sa)
        xu, ru = data(ua)
        est = MLPZPD(hidden=self.cfg.zpd_hidden, epochs=self.cfg.zpd_epochs, seed=self.seed)
        est.fit(xs, rs, xu, ru, norm=self.cfg.zpd_norm)
        return est

    # -- the whole learning run ------------------------------------------------------------

    def learn(self, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
        c, t0 = self.cfg, time.time()
        train: list[Episode] = []
        curve: list[dict[str, Any]] = []
        heatmap: dict[str, Any] | None = None
        seed_base = 1_000_000 * (self.seed + 1)

        def checkpoint(n_done: int) -> None:
            nonlocal heatmap
            sa, ua = self.evaluate(c.eval_episodes, seed_base + 500_000 + n_done * 100)
            curve.append(
                {
                    "episode": n_done,
                    "unassisted_return": float(np.mean([e.ret for e in ua])),
                    "assisted_return": float(np.mean([e.ret for e in sa])),
                }
            )
            if self.method in methods.PSN_METHODS:
                est = self.update_zpd(sa, ua)
                self.phi, self.phi_fitted = est, est
                if self.method == "psn_phi_shuffled":  # same values, no information
                    visited = np.concatenate([e.states for e in sa + ua])
                    self.phi = methods.ShuffledPhi(est, visited, self.seed * 1000 + n_done)
                if self.method == "psn" and heatmap is None and n_done >= c.heatmap_at:
                    states = np.concatenate([e.states for e in sa + ua])
                    heatmap = {"episode": n_done, "xy": states[:, :2], "phi": est(states)}

        def on_episode(ep: Episode) -> None:
            train.append(ep)
            if progress:
                progress(1)
            if len(train) % c.eval_every == 0 and len(train) < c.episodes:
                checkpoint(len(train))

        self.run(
            self.slots,
            iter(range(seed_base, seed_base + c.episodes)),
            c.episodes,
            assisted=True,
            learn=True,
            on_episode=on_episode,
        )
        steps = sum(e.steps for e in train)
        sa, ua = self.evaluate(c.final_eval_episodes, seed_base + 900_000)
        curve.append(
            {
                "episode": c.episodes,
                "unassisted_return": float(np.mean([e.ret for e in ua])),
                "assisted_return": float(np.mean([e.ret for e in sa])),
            }
        )
        summary = {
            "method": self.method,
            "seed": self.seed,
            "episodes": c.episodes,
            "unassisted_return": float(np.mean([e.ret for e in ua])),
            "landing_rate": float(np.mean([e.landed for e in ua])),
            "assisted_return": float(np.mean([e.ret for e in sa])),
            "assisted_landing_rate": float(np.mean([e.landed for e in sa])),
            "crashes": int(sum(e.crashed for e in train)),
            "training_return": float(np.mean([e.ret for e in train])),
            "override_rate": (
                float(sum(e.overrides for e in train) / steps)
                if self.method in ("bragg", "reddy")
                else float("nan")
            ),
            # the shared policy (Eq. 1) PSN and blended sample from, and their mean alpha / alpha'
            "pi_shared": c.pi_shared.name if self.method in methods.SHARED_METHODS else "",
            "alpha_mean": (self.alpha_sum / self.alpha_steps if self.alpha_steps else float("nan")),
            # PSN: the share of training decisions where J had a choice of first action
            "beam_choice_rate": (
                self.beam_choices / self.alpha_steps
                if self.method in methods.PSN_METHODS and self.alpha_steps
                else float("nan")
            ),
            "env_steps": int(steps),
            "wall_s": time.time() - t0,
        }
        return {"summary": summary, "curve": curve, "heatmap": heatmap}

    def close(self) -> None:
        for s in self.slots + self.eval_slots:
            s.env.close()
            for model in s.models:
                model.close()
