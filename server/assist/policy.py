"""The `none`, `blended` and `blended_matched` policies (Eq. 1) and `make_policy`, which builds
any policy from the study protocol's parameters.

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

__all__ = [
    "AssistancePolicy",
    "BlendedPolicy",
    "Decision",
    "MatchedBlendedPolicy",
    "NonePolicy",
    "make_policy",
]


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

    def alpha_now(self, sim: Any) -> float:
        """The alpha of this tick: the protocol's, fixed."""
        return self.params.alpha

    def act(self, sim: Any, user_control: np.ndarray) -> Decision:
        alpha = self.alpha_now(sim)
        u_user = clamp_control(user_control)
        u_exp = self.expert.control(sim)
        applied = clamp_control(blend_continuous(u_user, u_exp, alpha))
        return Decision(applied, alpha, self.phi_of(sim_state(sim)), None, self.expert.goal())

    def close(self) -> None:
        self.expert.close()


class MatchedBlendedPolicy(BlendedPolicy):
    """Blended (Eq. 1, the same `act`) at an alpha drawn from `params.alpha_samples`, PSN's
    alpha' distribution, anew every `replan_s` of simulated time (the interval at which racing
    PSN searches its beam), whatever the state: the control for how much PSN assists, apart
    from where it nudges (docs/psn.md, "Matched assistance").

    The draws come from a Generator seeded with (params.seed, the trial's reset seed), as
    parking PSN's beam is: a trial replays exactly, and two trials differ."""

    mode = "blended_matched"

    def __init__(self, task: str, params: AssistParams, expert: Expert) -> None:
        if not params.alpha_samples:
            raise ValueError("blended_matched needs alpha_samples (psnlab matched-alpha)")
        super().__init__(task, params, expert)
        self.samples = params.alpha_samples
        self.every = 1  # ticks per draw; set from the sim's dt at reset
        self.rng = np.random.default_rng(params.seed)
        self._block = -1  # the replan interval the current alpha was drawn for
        self._alpha = params.alpha_samples[0]

    def reset(self, sim: Any) -> None:
        super().reset(sim)
        self.every = max(int(round(self.params.replan_s / sim.dt)), 1)
        seed = int(getattr(sim, "episode_seed", 0) or 0)
        self.rng = np.random.default_rng([self.params.seed, seed])
        self._block = -1

    def alpha_now(self, sim: Any) -> float:
        block = int(sim.tick) // self.every
        while self._block < block:  # one draw per interval, in order, so a replay matches
            self._alpha = self.samples[int(self.rng.integers(len(self.samples)))]
            self._block += 1
        return self._alpha


def make_policy(
    mode: str, task: Any, params: dict[str, Any] | AssistParams | None = None
) -> AssistancePolicy:
    """Build the policy for `mode` (none | blended | blended_matched | psn) on `task` ("racing"
    | "parking", or a task object) with the protocol's parameters (paper defaults for anything
    not given)."""
    p = params if isinstance(params, AssistParams) else AssistParams.from_dict(params or {})
    name = task_name(task)
    if mode == "none":
        return NonePolicy(name, p)
    if mode in ("blended", "blended_matched"):
        cls = BlendedPolicy if mode == "blended" else MatchedBlendedPolicy
        if mode == "blended_matched" and not p.alpha_samples:  # before an expert starts
            raise ValueError("blended_matched needs alpha_samples (psnlab matched-alpha)")
        if name == "racing":
            from server.control.racing_expert import RacingExpert

            return cls(name, p, RacingExpert(p))
        from server.control.parking_expert import ParkingExpert

        return cls(name, p, ParkingExpert(p))
    if mode == "psn":
        if name == "racing":
            from server.assist.racing_psn import RacingPSN

            return RacingPSN(name, p)
        from server.assist.parking_psn import ParkingPSN

        return ParkingPSN(name, p)
    raise ValueError(f"unknown assistance mode {mode!r}: use none, blended, blended_matched or psn")
