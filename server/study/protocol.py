"""Protocols as data: a YAML file in study_protocols/, validated by these pydantic models.

A protocol says what a participant meets, in order (consent, instructions, controls check, the
trials of each phase, the questionnaire, the debrief), and with which assistance. The browser
never decides any of it."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from server.assist.params import AssistParams

Task = Literal["racing", "parking"]
Mode = Literal["none", "blended", "psn"]
PhaseName = Literal["baseline", "practice", "evaluation", "evaluation_ood", "calibration"]
StartVariant = Literal["default", "in_distribution", "out_of_distribution", "candidates"]


class ProtocolError(ValueError):
    """An invalid protocol file: the message names the file, the field and the problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Phase(_Strict):
    name: PhaseName
    trials: Annotated[int, Field(ge=1, le=100)] = 1
    # "condition" means the participant's assigned condition; a mode name fixes it.
    assistance: Literal["none", "blended", "psn", "condition"] = "none"
    # calibration only: a mix of modes shuffled per participant, e.g. {blended: 2, none: 2}
    mix: dict[Mode, Annotated[int, Field(ge=1)]] | None = None
    start: StartVariant = "default"

    @model_validator(mode="after")
    def _mix_counts(self) -> Phase:
        if self.mix is not None and sum(self.mix.values()) != self.trials:
            raise ValueError(f"mix adds up to {sum(self.mix.values())}, not trials={self.trials}")
        return self


class TrialSettings(_Strict):
    time_limit_s: Annotated[float, Field(gt=0, le=1800)] = 180.0
    countdown_s: Annotated[float, Field(ge=0, le=10)] = 3.0
    laps: Annotated[int, Field(ge=1, le=10)] = 1
    # after a dropped connection: wait this long for the participant, then interrupt the trial
    reconnect_grace_s: Annotated[float, Field(ge=0, le=600)] = 20.0


class AssistSettings(_Strict):
    """Per-mode parameters of the assistance policies (the paper's values are the defaults)."""

    blended: AssistParams = AssistParams()
    psn: AssistParams = AssistParams()


class Assignment(_Strict):
    method: Literal["permuted_blocks"] = "permuted_blocks"
    blocks_of: Annotated[int, Field(ge=1, le=10)] = 2  # block size = blocks_of x conditions


class Item(_Strict):
    id: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,63}$")]
    type: Literal["likert", "text"]
    prompt: str
    scale: Annotated[int, Field(ge=2, le=11)] = 7
    labels: tuple[str, str] = ("Strongly disagree", "Strongly agree")
    required: bool = True


class Texts(_Strict):
    consent: str
    instructions: str
    debrief: str = "Thank you for taking part."


class Protocol(_Strict):
    name: str
    version: int = 1
    task: Task
    task_options: dict[str, Any] = {}
    conditions: Annotated[list[Mode], Field(min_length=1)]
    assignment: Assignment = Assignment()
    show_assistance: bool = False  # whether the participant sees that assistance is active
    show_nudge_target: bool = False
    texts: Texts
    phases: Annotated[list[Phase], Field(min_length=1)]
    trial: TrialSettings = TrialSettings()
    assist: AssistSettings = AssistSettings()
    questionnaire: list[Item] = []

    @model_validator(mode="after")
    def _consistent(self) -> Protocol:
        if len(set(self.conditions)) != len(self.conditions):
            raise ValueError("conditions must not repeat")
        ids = [i.id for i in self.questionnaire]
        if len(set(ids)) != len(ids):
            raise ValueError("questionnaire item ids must be unique")
        for p in self.phases:
            if p.name == "calibration" and p.mix is None:
                raise ValueError("a calibration phase needs a mix of assistance modes")
            if p.start == "candidates" and self.task != "parking":
                raise ValueError("start: candidates exists only for the parking task")
        return self

    def n_trials(self) -> int:
        return sum(p.trials for p in self.phases)


def _where(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def parse_protocol(text: str, source: str = "<protocol>") -> Protocol:
    """Validate protocol YAML; raise ProtocolError naming the source, the field and the problem."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "?"
        kind = exc.__class__.__name__
        raise ProtocolError(f"{source}: {where}: not valid YAML ({kind})") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"{source}: (top level): expected a mapping of protocol fields")
    try:
        return Protocol.model_validate(data)
    except ValidationError as exc:
        lines = [f"{source}: {_where(e['loc'])}: {e['msg']}" for e in exc.errors()]
        raise ProtocolError("\n".join(lines)) from None


def load_protocol(path: str | Path) -> tuple[Protocol, str]:
    """Read and validate a protocol file; returns the model and the file's text (to freeze)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ProtocolError(f"{path}: cannot read the file ({exc.strerror})") from None
    return parse_protocol(text, str(path)), text


def protocol_hash(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
