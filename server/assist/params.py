"""Assistance parameters: every value comes from the study protocol; defaults are the paper's."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Mode = Literal["none", "blended", "psn"]
TaskName = Literal["racing", "parking"]


class AssistParams(BaseModel):
    """Parameters of `make_policy`. Unknown keys are an error, so a typo in a protocol is caught.

    Racing (Section 5.1): B = 5 expert trajectories, R = inverse trajectory length.
    Parking (Section 5.2): B = 8 start-of-parking candidates, R constant, NMPC every 8 frames."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    alpha: float = Field(0.8, ge=0.0, le=1.0, description="assistance level of Eq. 1")
    w1: float = Field(0.5, ge=0.0, le=1.0, description="weight of mean phi_zpd in Eq. 2")
    w2: float = Field(0.5, ge=0.0, le=1.0, description="weight of R(tau) in Eq. 2")
    beam: int | None = Field(None, ge=1, description="B; default 5 (racing) or 8 (parking)")
    adaptive_alpha: bool = Field(True, description="alpha' = alpha (1 - phi) in psn (Alg. 1)")
    # racing
    interval_m: float = Field(60.0, gt=0, description="spacing of the PSN decision intervals")
    horizon_s: float = Field(1.0, gt=0, le=10, description="T of a beam rollout, in seconds")
    replan_s: float = Field(0.5, gt=0, le=10, description="time between beam searches")
    user_model: Literal["hold", "zero"] = Field(
        "hold", description="user's control over the horizon: hold the last input, or none"
    )
    lookahead_m: float = Field(7.0, gt=0, description="pure-pursuit shortest look-ahead")
    lookahead_s: float = Field(0.45, ge=0, description="look-ahead time (x speed)")
    speed_scale: float = Field(0.95, gt=0, le=1.5, description="share of the expert laps' speed")
    corridor_m: float = Field(1.5, ge=0, description="waypoints kept this far inside the edges")
    # parking
    nmpc_every: int = Field(8, ge=1, description="frames between NMPC queries")
    nmpc_horizon: int = Field(40, ge=5, description="NMPC steps N")
    nmpc_dt: float = Field(0.25, gt=0, description="NMPC step length, s")
    nmpc_sync: bool = Field(False, description="solve inline (deterministic offline runs)")
    # estimator: "default" (shipped in server/assist/data) or a stored artifact version; the
    # study layer resolves a version and passes the artifact's `to_dict()` as `zpd`.
    estimator: str = "default"
    zpd: dict[str, Any] | None = None
    seed: int = 0

    @model_validator(mode="after")
    def _weights(self) -> AssistParams:
        if self.w1 + self.w2 <= 0:
            raise ValueError("w1 + w2 must be positive")
        return self

    def beam_for(self, task: str) -> int:
        if self.beam is not None:
            return self.beam
        return 5 if task == "racing" else 8
