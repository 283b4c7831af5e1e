"""Protocols as data: a YAML file in study_protocols/, validated by these pydantic models.

A protocol says what a participant meets, in order (consent, instructions, controls check, the
trials of each phase, the questionnaire, the debrief), and with which assistance. The browser
never decides any of it."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from server.assist.params import AssistParams
from server.sim import TRACK_NAMES
from server.study.client_conditions import ExcludeTrialsIf, SystemCheckSettings
from server.study.instruments import MAX_ID as INSTRUMENT_MAX_ID
from server.study.instruments import answer_ids
from server.study.recruitment import Recruitment

Task = Literal["racing", "parking"]
Mode = Literal["none", "blended", "psn"]
PhaseName = Literal["baseline", "practice", "evaluation", "evaluation_ood", "calibration"]
StartVariant = Literal["default", "in_distribution", "out_of_distribution", "candidates"]
# The start variants each task's reset accepts (server/study/plan.py:reset_options maps them).
TASK_STARTS: dict[str, tuple[str, ...]] = {
    "racing": ("default",),
    "parking": ("default", "in_distribution", "out_of_distribution", "candidates"),
}
MAX_PROTOCOL_BYTES = 256 * 1024  # a protocol is a page of YAML; bounds what one upload stores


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


class RacingOptions(_Strict):
    """What a protocol may set on the racing task (laps and time limit are in `trial`)."""

    track: str = "psn_park"  # a shipped circuit by name: an upload never names a server file

    @field_validator("track")
    @classmethod
    def _shipped(cls, v: str) -> str:
        if v not in TRACK_NAMES:
            raise ValueError(f"unknown track (shipped: {', '.join(TRACK_NAMES)})")
        return v


class ParkingOptions(_Strict):
    """Nothing on the parking task is set here: each phase's `start` picks the start poses."""


TASK_OPTIONS: dict[str, type[_Strict]] = {"racing": RacingOptions, "parking": ParkingOptions}
# task arguments that the `trial` section sets, so that the runner and the task agree
TRIAL_FIELDS = {"time_limit": "trial.time_limit_s", "laps": "trial.laps"}


class AssistSettings(_Strict):
    """Per-mode parameters of the assistance policies (the paper's values are the defaults)."""

    blended: AssistParams = AssistParams()
    psn: AssistParams = AssistParams()


class ZpdRefit(_Strict):
    """Refit phi_zpd for each PSN participant during the study (Algorithm 1's UpdateZPD):
    after every `every_trials` of their completed trials, from their assisted and unassisted
    trials so far (or the last `window_trials`), on top of the study's frozen estimator as the
    prior (server/study/refit.py)."""

    every_trials: Annotated[int, Field(ge=1, le=100)]
    # refit on their last this many completed trials (None: all of them). A learner's
    # learnable region moves as they learn: old trials describe where it was
    # (`psnlab bench refit`, docs/psn.md)
    window_trials: Annotated[int, Field(ge=1, le=1000)] | None = None
    # how many of the participant's own data points the population estimator counts as:
    # racing states (10 Hz, so 600 = a minute of driving), parking attempts
    prior_weight: Annotated[float, Field(gt=0, le=1e6)] | None = None

    def weight_for(self, task: str) -> float:
        if self.prior_weight is not None:
            return self.prior_weight
        return 600.0 if task == "racing" else 2.0


class Assignment(_Strict):
    method: Literal["permuted_blocks"] = "permuted_blocks"
    blocks_of: Annotated[int, Field(ge=1, le=10)] = 2  # block size = blocks_of x conditions


class Item(_Strict):
    id: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,63}$")]
    type: Literal["likert", "text", "nasa_tlx"]  # nasa_tlx: server/study/instruments.py
    prompt: str = ""  # required for likert and text; an instrument has its own
    scale: Annotated[int, Field(ge=2, le=11)] = 7
    labels: tuple[str, str] = ("Strongly disagree", "Strongly agree")
    required: bool = True

    @model_validator(mode="after")
    def _prompt(self) -> Item:
        if self.type == "nasa_tlx":
            if len(self.id) > INSTRUMENT_MAX_ID:  # its stored ids get a subscale suffix
                raise ValueError(f"id: at most {INSTRUMENT_MAX_ID} characters for nasa_tlx")
        elif not self.prompt.strip():
            raise ValueError(f"a {self.type} item needs a prompt")
        return self


class WithdrawalSettings(_Strict):
    """What a participant's withdrawal does to their data (server/study/withdrawal.py)."""

    data: Literal["keep", "delete"] = "keep"  # delete: trials, samples and answers go
    message: str = (
        "You have withdrawn from the study. Thank you for the time you gave it; "
        "you do not need to do anything else."
    )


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
    zpd_refit: ZpdRefit | None = None  # None: every trial runs on the study's frozen phi_zpd
    questionnaire: list[Item] = []
    recruitment: Recruitment | None = None  # a panel's link parameters and end URLs
    withdrawal: WithdrawalSettings = WithdrawalSettings()
    # the page's check of the participant's machine before consent ends (client_conditions.py)
    system_check: SystemCheckSettings = SystemCheckSettings()
    # trials the analysis excludes by their recorded client conditions (analysis/client.py)
    exclude_trials_if: ExcludeTrialsIf | None = None

    @field_validator("task_options")
    @classmethod
    def _task_options(cls, v: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        task = info.data.get("task")
        if task is None:
            return v  # the task's own error is reported
        schema = TASK_OPTIONS[task]
        allowed = ", ".join(schema.model_fields) or "none"
        for key in v:
            if key in TRIAL_FIELDS:
                raise ValueError(f"{key!r} is not a task option: set {TRIAL_FIELDS[key]} instead")
            if key not in schema.model_fields:
                raise ValueError(f"unknown key {key!r} for the {task} task (allowed: {allowed})")
        try:
            return schema.model_validate(v).model_dump()
        except ValidationError as exc:
            e = exc.errors()[0]
            raise ValueError(f"{_where(e['loc'])}: {_msg(e['msg'])}") from None

    @model_validator(mode="after")
    def _consistent(self) -> Protocol:
        if len(set(self.conditions)) != len(self.conditions):
            raise ValueError("conditions must not repeat")
        ids = [a for i in self.questionnaire for a in answer_ids(i)]  # an instrument's too
        if len(set(ids)) != len(ids):
            raise ValueError("questionnaire item ids must be unique")
        for i, p in enumerate(self.phases):
            if p.name == "calibration" and p.mix is None:
                raise ValueError("a calibration phase needs a mix of assistance modes")
            if p.start not in TASK_STARTS[self.task]:
                raise ValueError(
                    f"phases.{i}.start: {p.start!r} is not a start of the "
                    f"{self.task} task (allowed: {', '.join(TASK_STARTS[self.task])})"
                )
        if self.task == "parking" and self.trial.laps != 1:
            raise ValueError(
                "trial.laps: a parking trial is one attempt, it has no laps; leave trial.laps at 1"
            )
        return self

    def n_trials(self) -> int:
        return sum(p.trials for p in self.phases)

    def failure_penalty_s(self) -> float:
        """What an unfinished attempt's time counts as: the trial's time limit. The one
        penalty of the estimator's training labels and of the analysis's gains."""
        return float(self.trial.time_limit_s)

    def task_kwargs(self) -> dict[str, Any]:
        """The arguments of `make_task(self.task, **kwargs)`: the one place a protocol becomes a
        task, so the task ends at the protocol's time limit and laps, as the runner does."""
        kwargs: dict[str, Any] = {**self.task_options, "time_limit": self.trial.time_limit_s}
        if self.task == "racing":
            kwargs["laps"] = self.trial.laps
        return kwargs


def _where(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def _msg(msg: str) -> str:
    return msg.removeprefix("Value error, ")  # pydantic's prefix for our own checks


class _AliasError(yaml.YAMLError):
    def __init__(self, mark: Any) -> None:
        super().__init__("alias")
        self.problem_mark = mark


class _NoAliasLoader(yaml.SafeLoader):
    """SafeLoader without aliases: `*x` could expand a small upload a million-fold."""

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            raise _AliasError(self.peek_event().start_mark)
        return super().compose_node(parent, index)


def parse_protocol(text: str, source: str = "<protocol>") -> Protocol:
    """Validate protocol YAML; raise ProtocolError naming the source, the field and the problem."""
    if len(text.encode("utf-8")) > MAX_PROTOCOL_BYTES:
        raise ProtocolError(f"{source}: the protocol is over {MAX_PROTOCOL_BYTES // 1024} KiB")
    try:
        data = yaml.load(text, Loader=_NoAliasLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "?"
        if isinstance(exc, _AliasError):
            raise ProtocolError(f"{source}: {where}: YAML aliases (&/*) are not allowed") from None
        kind = exc.__class__.__name__
        raise ProtocolError(f"{source}: {where}: not valid YAML ({kind})") from None
    except RecursionError:
        raise ProtocolError(f"{source}: the YAML is nested too deeply") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"{source}: (top level): expected a mapping of protocol fields")
    try:
        return Protocol.model_validate(data)
    except ValidationError as exc:
        lines = [f"{source}: {_where(e['loc'])}: {_msg(e['msg'])}" for e in exc.errors()]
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
