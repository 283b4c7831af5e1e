"""The `none` and `blended` policies (Eq. 1) and `make_policy`, which builds any policy from
the study protocol's parameters.

A policy turns the participant's raw control into the applied one each tick:
`policy.reset(sim)` at trial start, `policy.act(sim, user_control) -> Decision` every tick, and
`policy.close()` at trial end (it stops background solvers). The interface is in `base.py`;
`psn` lives in `racing_psn.py` and `parking_psn.py`."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.assist.base import AssistancePolicy, Decision, Expert, sim_state, task_name
from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.sim.vehicle import clamp_control

__all__ = ["AssistancePolicy", "BlendedPolicy", "Decision", "NonePolicy", "make_policy"]


class NonePolicy(AssistancePolicy):
    """Self-practice: the user's control, clamped. phi_zpd is still reported for analysis."""

    mode = "none"

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        return Decision(clamp_control(user_control), 0.0, self.phi_of(sim_state(sim)))


class BlendedPolicy(AssistancePolicy):
    """Blended shared autonomy, Eq. 1: applied = alpha * expert + (1 - alpha) * user."""

    mode = "blended"

    def __init__(self, task: str, params: AssistParams, expert: Expert) -> None:
        super().__init__(task, params)
        self.expert = expert

    def reset(self, sim: Any) -> None:
        self.expert.reset(sim)

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        u_user = clamp_control(user_control)
        u_exp = self.expert.control(sim)
        applied = clamp_control(blend_continuous(u_user, u_exp, self.params.alpha))
        return Decision(
            applied, self.params.alpha, self.phi_of(sim_state(sim)), None, self.expert.goal()
        )

    def close(self) -> None:
        self.expert.close()


def make_policy(
    mode: str, task: Any, params: dict[str, Any] | AssistParams | None = None
) -> AssistancePolicy:
    """Build the policy for `mode` (none | blended | psn) on `task` ("racing" | "parking", or a
    task object) with the protocol's parameters (paper defaults for anything not given)."""
    p = params if isinstance(params, AssistParams) else AssistParams.from_dict(params or {})
    name = task_name(task)
    if mode == "none":
        return NonePolicy(name, p)
    if mode == "blended":
        if name == "racing":
            from server.control.racing_expert import RacingExpert

            return BlendedPolicy(name, p, RacingExpert(p))
        from server.control.parking_expert import ParkingExpert

        return BlendedPolicy(name, p, ParkingExpert(p))
    if mode == "psn":
        if name == "racing":
            from server.assist.racing_psn import RacingPSN

            return RacingPSN(name, p)
        from server.assist.parking_psn import ParkingPSN

        return ParkingPSN(name, p)
    raise ValueError(f"unknown assistance mode {mode!r}: use none, blended or psn")
