"""PSN for Parallel Parking (Section 5.2, Eq. 2): B = 8 candidate start-of-parking states; the
one of highest J = w1 * phi_zpd(candidate) + w2 * R, with R constant, becomes the goal of the
approach's pure-pursuit controller; the NMPC then parks. pi_shared blends the expert with the
user at alpha' = alpha (1 - phi_zpd(s)) (Algorithm 1, line 13).

The beam's trajectories end at the candidates, and learnability is estimated over approach end
states (the table of server/assist/zpd.py), so each trajectory's mean phi is the phi of its
candidate; with R constant the choice is the most learnable candidate, as the paper states."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.assist.policy import AssistancePolicy, Decision, sim_state
from server.assist.psn_core import adaptive_alpha, select_beam
from server.control.parking_expert import DEFAULT_CANDIDATE, ParkingExpert
from server.sim.vehicle import clamp_control

R_CONSTANT = 1.0


class ParkingPSN(AssistancePolicy):
    mode = "psn"

    def __init__(self, task: str, params: AssistParams) -> None:
        super().__init__(task, params)
        self.beam = params.beam_for("parking")
        self.expert = ParkingExpert(params)
        self.candidate: int | None = None

    def choose(self, candidates: np.ndarray) -> int:
        """Eq. 2 over the beam of candidate start-of-parking states."""
        if self.phi_zpd is None:
            return DEFAULT_CANDIDATE
        phi = self.phi_zpd(candidates)[:, None]
        return select_beam(phi, np.full(len(candidates), R_CONSTANT), self.params.w1,
                           self.params.w2)

    def reset(self, sim: Any) -> None:
        cands = np.asarray(sim.task.parking_start_candidates, float)
        if self.beam > len(cands):
            raise ValueError(f"beam B = {self.beam} but the task has {len(cands)} candidates")
        cands = cands[: self.beam]
        self.candidate = self.choose(cands)
        self.expert.set_goal(cands[self.candidate])
        self.expert.reset(sim)

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        u_user = clamp_control(user_control)
        state = sim_state(sim)
        phi_s = self.phi_of(state)
        phi_a = 0.0 if not np.isfinite(phi_s) else phi_s
        alpha_p = float(adaptive_alpha(self.params.alpha, phi_a)
                        if self.params.adaptive_alpha else self.params.alpha)
        u_exp = self.expert.control(sim)
        applied = clamp_control(blend_continuous(u_user, u_exp, alpha_p))
        return Decision(applied, alpha_p, phi_s, self.candidate, self.expert.goal())

    def close(self) -> None:
        self.expert.close()
