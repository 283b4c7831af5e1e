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
from server.study.schedule import MAX_HOURS, MAX_SESSIONS

Task = Literal["racing", "parking"]
Mode = Literal["none", "blended", "blended_matched", "psn"]
PhaseName = Literal[
    "baseline", "practice", "evaluation", "evaluation_ood", "calibration", "familiarisation"
]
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
    assistance: Literal["none", "blended", "blended_matched", "psn", "condition"] = "none"
    # calibration only: a mix of modes shuffled per participant, e.g. {blended: 2, none: 2}
    mix: dict[Mode, Annotated[int, Field(ge=1)]] | None = None
    start: StartVariant = "default"
    # which session (from 1) the phase belongs to: set from `sessions:` (the frozen protocol
    # stores the phases flat, each with its session); None in a one-sitting protocol
    session: Annotated[int, Field(ge=1, le=MAX_SESSIONS)] | None = None

    @model_validator(mode="after")
    def _mix_counts(self) -> Phase:
        if self.mix is not None and sum(self.mix.values()) != self.trials:
            raise ValueError(f"mix adds up to {sum(self.mix.values())}, not trials={self.trials}")
        return self


class SessionSpec(_Strict):
    """One session of a protocol (`sessions:` item; the rules: server/study/schedule.py)."""

    name: Annotated[str, Field(max_length=80)] = ""  # shown to the participant; "Session k"
    # hours after the previous session ended (its last trial) that this one opens; the first
    # session has none: it begins at consent
    opens_after_h: Annotated[float, Field(le=MAX_HOURS)] | None = None
    # hours the session stays open once it has opened (then it is missed)
    window_h: Annotated[float, Field(gt=0, le=MAX_HOURS)] | None = None
    # what a missed window means: the participation ends there, or goes on with the next
    # session (scheduled from the missed window's close)
    if_missed: Literal["end", "continue"] = "end"
    # the return page's words when the session is open ("Welcome back ...")
    text: Annotated[str, Field(max_length=5000)] = ""
    # a recruitment panel's completion URL for this session (e.g. a Prolific follow-up study's);
    # a template like recruitment.completion_url, `{completion_code}` = this session's code
    completion_url: str | None = None
    # and its "Return to the panel" link after a withdrawal during it (recruitment.return_url)
    return_url: str | None = None
    # the session's phases (the nested form); the frozen protocol stores them flat, in the
    # protocol's `phases` with each phase's `session`
    phases: list[Phase] | None = None

    @field_validator("opens_after_h")
    @classmethod
    def _not_before_the_end(cls, v: float | None) -> float | None:
        if v is not None and v < 0:
            raise ValueError(
                "a session cannot open before the previous one has ended: opens_after_h "
                "counts hours from the previous session's end and must be 0 or more"
            )
        return v

    def label(self, number: int) -> str:
        return self.name or f"Session {number}"


class Reminders(_Strict):
    """Return-visit reminders (server/study/reminders.py): the message the dashboard shows for
    copying, and whether the participant page asks for an e-mail address to send it to (stored
    apart from the pseudonymous data, deleted once no session is left to remind of, and with
    the study; never stored when this is false)."""

    ask_email: bool = False
    # placeholders: {study} {session} {session_number} {n_sessions} {opens} {closes} {link}
    message: Annotated[str, Field(min_length=1, max_length=5000)] = (
        "Hello, this is a reminder from the {study} team: {session} (session "
        "{session_number} of {n_sessions}) is open from {opens} until {closes}. Please take "
        "part with your personal link: {link}\nThank you!"
    )
    subject: Annotated[str, Field(min_length=1, max_length=200)] = "{study}: {session} is open"

    @field_validator("message", "subject")
    @classmethod
    def _placeholders(cls, v: str) -> str:
        import string

        known = {"study", "session", "session_number", "n_sessions", "opens", "closes", "link"}
        try:
            names = [n for _, n, _, _ in string.Formatter().parse(v) if n is not None]
        except ValueError as exc:
            raise ValueError(f"not a valid template ({exc})") from None
        bad = sorted(set(names) - known)
        if bad:
            raise ValueError(
                f"unknown placeholder {{{bad[0]}}} (known: "
                + ", ".join(f"{{{k}}}" for k in sorted(known))
                + ")"
            )
        return v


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
    # blended at an alpha redrawn every replan_s from alpha_samples (PSN's alpha'
    # distribution): the control arm for the amount of PSN's assistance (docs/psn.md)
    blended_matched: AssistParams = AssistParams()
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
    # one sitting; or grouped into `sessions` (schedule.py), which then fill it (_group_sessions)
    phases: list[Phase]
    sessions: Annotated[list[SessionSpec], Field(min_length=1, max_length=MAX_SESSIONS)] | None = (
        None
    )
    reminders: Reminders = Reminders()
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

    @model_validator(mode="before")
    @classmethod
    def _phases_from_sessions(cls, data: Any) -> Any:
        """The nested form (each session with its phases) has no top-level phases: they are
        filled from the sessions after validation; without either, `phases` is required."""
        if isinstance(data, dict) and "sessions" in data and "phases" not in data:
            return {**data, "phases": []}
        return data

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
        self._group_sessions()
        if len(set(self.conditions)) != len(self.conditions):
            raise ValueError("conditions must not repeat")
        ids = [a for i in self.questionnaire for a in answer_ids(i)]  # an instrument's too
        if len(set(ids)) != len(ids):
            raise ValueError("questionnaire item ids must be unique")
        for i, p in enumerate(self.phases):
            if p.name == "calibration" and p.mix is None:
                raise ValueError("a calibration phase needs a mix of assistance modes")
            if p.name == "familiarisation":
                first = i == 0 or self.phases[i - 1].session != p.session
                if p.mix is not None or not first:
                    raise ValueError(
                        f"phases.{i}: a familiarisation phase comes first in its session "
                        "(a warm-up before the session's trials) and has no mix"
                    )
            if p.start not in TASK_STARTS[self.task]:
                raise ValueError(
                    f"phases.{i}.start: {p.start!r} is not a start of the "
                    f"{self.task} task (allowed: {', '.join(TASK_STARTS[self.task])})"
                )
        if "blended_matched" in self.modes() and self.assist.blended_matched.alpha_samples is None:
            raise ValueError(
                "assist.blended_matched.alpha_samples: the blended_matched condition draws its "
                "alpha from these samples of PSN's alpha'; measure them on a pilot or "
                "calibration study with PSN trials (psnlab matched-alpha --study N) and paste "
                "its snippet into the protocol"
            )
        if self.task == "parking" and self.trial.laps != 1:
            raise ValueError(
                "trial.laps: a parking trial is one attempt, it has no laps; leave trial.laps at 1"
            )
        return self

    def _group_sessions(self) -> None:
        """`sessions:` with their phases nested become the flat form the frozen protocol is
        stored in: the protocol's phases in order, each with its session; then the sessions'
        own rules (the first begins at consent, every later one opens and closes)."""
        if self.sessions is None:
            for i, p in enumerate(self.phases):
                if p.session is not None:
                    raise ValueError(f"phases.{i}.session: the protocol has no sessions")
            if not self.phases:
                raise ValueError("phases: a protocol needs at least one phase")
            return
        nested = [s.phases is not None for s in self.sessions]
        if any(nested):
            if not all(nested):
                k = nested.index(False)
                raise ValueError(f"sessions.{k}.phases: every session lists its own phases")
            if self.phases:
                raise ValueError(
                    "phases: with sessions, each session lists its phases (leave out the "
                    "top-level phases)"
                )
            flat = []
            for k, s in enumerate(self.sessions):
                if not s.phases:
                    raise ValueError(f"sessions.{k}.phases: a session needs at least one phase")
                flat += [p.model_copy(update={"session": k + 1}) for p in s.phases]
                s.phases = None
            self.phases = flat
        else:  # the flat form: every phase names its session, in order, none left empty
            if not self.phases:
                raise ValueError("phases: a protocol needs at least one phase")
            last = 0
            for i, p in enumerate(self.phases):
                if p.session is None or not last <= p.session <= last + 1 or p.session < 1:
                    raise ValueError(
                        f"phases.{i}.session: phases go session by session, from 1, none "
                        f"empty (expected {max(last, 1)} or {last + 1})"
                    )
                last = p.session
            if last != len(self.sessions):
                raise ValueError(
                    f"sessions: {len(self.sessions)} sessions, but the phases fill {last}"
                )
        for k, s in enumerate(self.sessions):
            if k == 0 and (s.opens_after_h is not None or s.window_h is not None):
                field = "opens_after_h" if s.opens_after_h is not None else "window_h"
                raise ValueError(
                    f"sessions.0.{field}: session 1 begins when the participant "
                    "consents; it has no opening time or window"
                )
            if k > 0 and s.opens_after_h is None:
                raise ValueError(
                    f"sessions.{k}.opens_after_h: every session after the first says when it "
                    "opens (hours after the previous session ends)"
                )
            if k > 0 and s.window_h is None:
                raise ValueError(
                    f"sessions.{k}.window_h: every session after the first says how long it "
                    "stays open (hours, more than 0)"
                )
            for name in ("completion_url", "return_url"):
                template = getattr(s, name)
                if template is None:
                    continue
                if self.recruitment is None:
                    raise ValueError(
                        f"sessions.{k}.{name}: needs a recruitment panel (recruitment:)"
                    )
                try:  # the recruitment section's own checks of such a template
                    Recruitment.model_validate({**self.recruitment.model_dump(), name: template})
                except ValidationError as exc:
                    msg = _msg(exc.errors()[0]["msg"]).removeprefix(f"{name}: ")
                    raise ValueError(f"sessions.{k}.{name}: {msg}") from None

    def modes(self) -> set[str]:
        """Every assistance mode a trial of this protocol can run with."""
        out: set[str] = set(self.conditions)
        for p in self.phases:
            out |= set(p.mix or ()) | ({p.assistance} - {"condition"})
        return out

    def session_specs(self) -> list[SessionSpec]:
        """The protocol's sessions (one, without a `sessions:` section)."""
        return list(self.sessions) if self.sessions else [SessionSpec()]

    def n_sessions(self) -> int:
        return len(self.sessions) if self.sessions else 1

    def phase_session(self, index: int) -> int:
        """The session (from 1) of phase `index`."""
        return self.phases[index].session or 1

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
