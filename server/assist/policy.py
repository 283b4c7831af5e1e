"""The assistance policy interface and the `none` and `blended` policies (Eq. 1).

A policy turns the participant's raw control into the applied one each tick:
`policy.reset(sim)` at trial start, `policy.act(sim, user_control) -> Decision` every tick, and
`policy.close()` at trial end (it stops background solvers). `make_policy` builds one from the
study protocol's parameters; `psn` lives in `racing_psn.py` and `parking_psn.py`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from server.assist.blending import blend_continuous
from server.assist.params import AssistParams
from server.assist.psn_core import BeamRecord
from server.assist.zpd import ZPDEstimator, from_dict, load_default
from server.sim.vehicle import clamp_control


@dataclass(frozen=True)
class Decision:
    applied: np.ndarray  # (3,) steer, throttle, brake sent to the sim
    alpha: float  # assistance level in effect (alpha' under psn)
    phi_zpd: float  # learnability of the current state (nan without an estimator)
    candidate: int | None = None  # beam candidate the planner chose (psn)
    goal: tuple[float, float] | None = None  # where the expert steers towards
    beam: BeamRecord | None = None  # set on the tick of a new PSN beam search, else None


class Expert(Protocol):
    """A task expert: reset at trial start, then one control (3,) per tick, fast."""

    def reset(self, sim: Any) -> None: ...

    def control(self, sim: Any) -> np.ndarray: ...

    def goal(self) -> tuple[float, float] | None: ...

    def close(self) -> None: ...


def task_name(task: Any) -> str:
    name = task if isinstance(task, str) else getattr(task, "name", type(task).__name__)
    name = str(name).lower()
    for known in ("racing", "parking"):
        if known in name:
            return known
    raise ValueError(f"unknown task {task!r}: use racing or parking")


def sim_state(sim: Any) -> np.ndarray:
    """The live vehicle state (7,)."""
    return np.asarray(sim.state, dtype=float)


def load_estimator(task: str, params: AssistParams) -> ZPDEstimator | None:
    """The protocol's artifact if given, else the shipped default (None if there is none)."""
    if params.zpd is not None:
        return from_dict(params.zpd)
    if params.estimator != "default":
        raise ValueError(f"estimator {params.estimator!r} must be resolved to its artifact "
                         "(pass the stored params as `zpd`) before make_policy")
    try:
        return load_default(task)
    except FileNotFoundError:
        return None


class AssistancePolicy(ABC):
    mode = "base"

    def __init__(self, task: str, params: AssistParams) -> None:
        self.task, self.params = task, params
        self.phi_zpd = load_estimator(task, params)

    def phi_of(self, state: np.ndarray) -> float:
        if self.phi_zpd is None:
            return float("nan")
        return float(self.phi_zpd(np.asarray(state, float)[None, :])[0])

    def reset(self, sim: Any) -> None:  # noqa: B027 - optional hook
        """Called once at trial start with the simulation."""

    @abstractmethod
    def act(self, sim: Any, user_control: np.ndarray) -> Decision: ...

    def close(self) -> None:  # noqa: B027 - optional hook
        """Stop background work (threads); the policy is not used afterwards."""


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
        return Decision(applied, self.params.alpha, self.phi_of(sim_state(sim)), None,
                        self.expert.goal())

    def close(self) -> None:
        self.expert.close()


def make_policy(mode: str, task: Any, params: dict[str, Any] | AssistParams | None = None
                ) -> AssistancePolicy:
    """Build the policy for `mode` (none | blended | psn) on `task` ("racing" | "parking", or a
    task object) with the protocol's parameters (paper defaults for anything not given)."""
    p = params if isinstance(params, AssistParams) else AssistParams(**(params or {}))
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
