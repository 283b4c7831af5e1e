"""Assistance parameters: every value comes from the study protocol; defaults are the paper's.

A frozen stdlib dataclass that checks itself, not a pydantic model: the participant's worker
builds one per trial and so never imports pydantic (~8 MB of every worker's resident memory,
figures: docs/performance.md). The protocol (`server.study.protocol`) validates it as a field
all the same: pydantic checks a dataclass's field types, honours `__pydantic_config__` (unknown
keys are an error, so a typo in a protocol is caught) and runs `__post_init__`, whose
ValueError it reports with the field's path."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Literal

Mode = Literal["none", "blended", "blended_matched", "psn"]
TaskName = Literal["racing", "parking"]
UserModel = Literal["hold", "zero"]

# field -> (lowest, highest, lowest allowed itself); None: unbounded on that side
_BOUNDS: dict[str, tuple[float | None, float | None, bool]] = {
    "alpha": (0.0, 1.0, True),
    "w1": (0.0, 1.0, True),
    "w2": (0.0, 1.0, True),
    "beam": (1, None, True),
    "interval_m": (0.0, None, False),
    "horizon_s": (0.0, 10.0, False),
    "replan_s": (0.0, 10.0, False),
    "lookahead_m": (0.0, None, False),
    "lookahead_s": (0.0, None, True),
    "speed_scale": (0.0, 1.5, False),
    "corridor_m": (0.0, None, True),
    "nmpc_every": (1, None, True),
    "nmpc_horizon": (5, None, True),
    "nmpc_dt": (0.0, None, False),
}
_INTEGERS = {"beam", "nmpc_every", "nmpc_horizon"}


def _alpha_samples(values: object) -> tuple[float, ...]:
    """`alpha_samples` checked: a non-empty sequence of numbers in [0, 1]."""
    if isinstance(values, str | bytes) or not isinstance(values, Iterable):
        raise ValueError(f"alpha_samples must be a list of numbers in [0, 1], not {values!r}")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise ValueError(f"alpha_samples must hold finite numbers, not {v!r}")
        a = float(v)
        if not 0.0 <= a <= 1.0:
            raise ValueError(f"alpha_samples must each be in [0, 1], not {v}")
        out.append(a)
    if not out:
        raise ValueError("alpha_samples must not be empty (measure them: psnlab matched-alpha)")
    return tuple(out)


@dataclass(frozen=True)
class AssistParams:
    """Parameters of `make_policy`.

    Racing (Section 5.1): B = 5 expert trajectories, R = inverse trajectory length.
    Parking (Section 5.2): B = 8 start-of-parking candidates, R constant, NMPC every 8 frames."""

    __pydantic_config__: ClassVar[dict[str, Any]] = {"extra": "forbid"}

    alpha: float = 0.8  # assistance level of Eq. 1
    w1: float = 0.5  # weight of mean phi_zpd in Eq. 2
    w2: float = 0.5  # weight of R(tau) in Eq. 2
    beam: int | None = None  # B; default 5 (racing) or 8 (parking)
    adaptive_alpha: bool = True  # alpha' = alpha (1 - phi) in psn (Alg. 1)
    # racing
    interval_m: float = 60.0  # spacing of the PSN decision intervals
    horizon_s: float = 1.0  # T of a beam rollout, in seconds
    replan_s: float = 0.5  # time between beam searches
    user_model: UserModel = "hold"  # user's control over the horizon: hold the last, or none
    lookahead_m: float = 7.0  # pure-pursuit shortest look-ahead
    lookahead_s: float = 0.45  # look-ahead time (x speed)
    speed_scale: float = 0.95  # share of the expert laps' speed
    corridor_m: float = 1.5  # waypoints kept this far inside the edges
    # parking
    nmpc_every: int = 8  # frames between NMPC queries
    nmpc_horizon: int = 40  # NMPC steps N
    nmpc_dt: float = 0.25  # NMPC step length, s
    nmpc_sync: bool = False  # solve inline (deterministic offline runs)
    # estimator: "default" (shipped in server/assist/data) or a stored artifact version; the
    # study layer resolves a version and passes the artifact's `to_dict()` as `zpd`.
    estimator: str = "default"
    zpd: dict[str, Any] | None = None
    seed: int = 0
    # blended_matched: the alphas it draws from (PSN's alpha' distribution, measured by
    # `psnlab matched-alpha`); None for every other mode
    alpha_samples: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name, (lo, hi, lo_closed) in _BOUNDS.items():
            v = getattr(self, name)
            if v is None and name == "beam":
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, not {v!r}")
            if name in _INTEGERS and not isinstance(v, int):
                raise ValueError(f"{name} must be a whole number, not {v!r}")
            if lo is not None and (v < lo or (v == lo and not lo_closed)):
                raise ValueError(f"{name} must be {'>=' if lo_closed else '>'} {lo}, not {v}")
            if hi is not None and v > hi:
                raise ValueError(f"{name} must be <= {hi}, not {v}")
        if self.user_model not in ("hold", "zero"):
            raise ValueError(f"user_model must be 'hold' or 'zero', not {self.user_model!r}")
        if self.w1 + self.w2 <= 0:
            raise ValueError("w1 + w2 must be positive")
        if self.alpha_samples is not None:
            # a tuple whatever came in (a list from JSON or YAML): frozen stays hashable
            object.__setattr__(self, "alpha_samples", _alpha_samples(self.alpha_samples))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> AssistParams:
        """From a protocol's (or a worker's) mapping; an unknown key is a ValueError."""
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown assistance parameter(s): {', '.join(sorted(unknown))}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def beam_for(self, task: str) -> int:
        if self.beam is not None:
            return self.beam
        return 5 if task == "racing" else 8
