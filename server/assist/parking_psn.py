"""PSN for Parallel Parking (Section 5.2, Eq. 2): B = 8 start-of-parking states are sampled per
attempt from the discretised approach region (`ParkingTask.parking_start_candidates`, its cell
centres); the one of highest J = w1 * phi_zpd(candidate) + w2 * R, with R constant, becomes the
goal of the approach's pure-pursuit controller; the NMPC then parks. pi_shared blends the expert
with the user at alpha' = alpha (1 - phi_zpd(s)) (Algorithm 1, line 13).

The beam's trajectories end at the candidates, and learnability is estimated over approach end
states (the table of server/assist/zpd.py), so each trajectory's mean phi is the phi of its
candidate; with R constant the choice is the most learnable candidate of the sample, as the
paper states. The sample is drawn from the trial's seed, so an attempt's beam is reproducible
and different attempts see different beams."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.assist.base import AssistancePolicy, Decision, sim_state
from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.assist.psn_core import BeamRecord, adaptive_alpha, score_j
from server.control.parking_expert import DEFAULT_CANDIDATE, ParkingExpert
from server.sim.vehicle import clamp_control

R_CONSTANT = 1.0


class ParkingPSN(AssistancePolicy):
    mode = "psn"

    def __init__(self, task: str, params: AssistParams) -> None:
        super().__init__(task, params)
        self.beam = params.beam_for("parking")
        self.expert = ParkingExpert(params)
        self.candidate: int | None = None  # index into the task's candidates
        self.sampled: np.ndarray | None = None  # the beam: candidate indices of this attempt
        self._record: BeamRecord | None = None

    def sample(self, n_candidates: int, seed: int) -> np.ndarray:
        """B distinct candidate indices for one attempt."""
        if self.beam > n_candidates:
            raise ValueError(f"beam B = {self.beam} but the task has {n_candidates} candidates")
        rng = np.random.default_rng([self.params.seed, seed])
        return np.sort(rng.choice(n_candidates, size=self.beam, replace=False))

    def choose(
        self, candidates: np.ndarray, alpha: float = 0.0, ids: np.ndarray | None = None
    ) -> int:
        """Eq. 2 over the beam of candidate start-of-parking states; index into `candidates`."""
        if self.phi_zpd is None:
            phi = np.zeros((len(candidates), 1))
        else:
            phi = self.phi_zpd(candidates)[:, None]
        reward = np.full(len(candidates), R_CONSTANT)
        j = score_j(phi, reward, self.params.w1, self.params.w2)
        best = int(np.argmax(j))  # ties go to the first candidate
        self._record = BeamRecord.of(phi, reward, j, best, alpha, candidates[:, :2], ids)
        return best

    def reset(self, sim: Any) -> None:
        cands = np.asarray(sim.task.parking_start_candidates, float)
        if self.phi_zpd is None:  # nothing to nudge towards: the textbook start
            self.sampled = np.array([DEFAULT_CANDIDATE])
        else:
            self.sampled = self.sample(len(cands), int(getattr(sim, "episode_seed", 0) or 0))
        alpha = self._alpha(sim_state(sim))
        self.candidate = int(self.sampled[self.choose(cands[self.sampled], alpha, self.sampled)])
        self.expert.set_goal(cands[self.candidate])
        self.expert.reset(sim)

    def _alpha(self, state: np.ndarray) -> float:
        phi_s = self.phi_of(state)
        phi_a = 0.0 if not np.isfinite(phi_s) else phi_s
        return float(
            adaptive_alpha(self.params.alpha, phi_a)
            if self.params.adaptive_alpha
            else self.params.alpha
        )

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        u_user = clamp_control(user_control)
        state = sim_state(sim)
        phi_s = self.phi_of(state)
        alpha_p = self._alpha(state)
        u_exp = self.expert.control(sim)
        applied = clamp_control(blend_continuous(u_user, u_exp, alpha_p))
        record, self._record = self._record, None  # reported once, on the first tick
        return Decision(applied, alpha_p, phi_s, self.candidate, self.expert.goal(), record)

    def close(self) -> None:
        self.expert.close()
