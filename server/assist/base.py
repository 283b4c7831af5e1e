"""The assistance policy interface: what every policy returns each tick (`Decision`), the
base class (`AssistancePolicy`), the expert interface, and how a policy finds its phi_zpd.
The policies themselves: `policy.py` (none, blended; `make_policy`), `racing_psn.py`,
`parking_psn.py`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from server.assist.params import AssistParams
from server.assist.psn_core import BeamRecord
from server.assist.zpd import ZPDEstimator, from_dict, load_default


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
        raise ValueError(
            f"estimator {params.estimator!r} must be resolved to its artifact "
            "(pass the stored params as `zpd`) before make_policy"
        )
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
        phi_one = getattr(self.phi_zpd, "phi_one", None)  # an estimator's path for one state
        if phi_one is not None:
            return float(phi_one(state))
        return float(self.phi_zpd(np.asarray(state, float)[None, :])[0])

    def reset(self, sim: Any) -> None:  # noqa: B027 - optional hook
        """Called once at trial start with the simulation."""

    @abstractmethod
    def act(self, sim: Any, user_control: np.ndarray) -> Decision: ...

    def close(self) -> None:  # noqa: B027 - optional hook
        """Stop background work (threads); the policy is not used afterwards."""
