"""The participant state machine, on the database.

A participant's place lives on the server (`participants.current_step`, an index into
`plan.steps(protocol)`); the page asks where it is and says which step it completes. A request
for any other step than the current one changes nothing and answers with the current view, so
double clicks, stale tabs and replays are harmless. Every change of state is an event."""

from __future__ import annotations

import datetime as dt
import secrets
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from server.storage import repo
from server.storage.models import Participant, QuestionnaireResponse, Study, Trial, utcnow
from server.study import clock, instruments, sessions
from server.study.plan import TrialSpec, steps, trial_plan
from server.study.protocol import Protocol

if TYPE_CHECKING:
    from server.study.estimators import TrialEstimator


class StepConflict(Exception):
    """The request names another step than the participant's current one."""


class BadAnswer(ValueError):
    """A questionnaire answer that does not fit its item."""


@dataclass
class Context:
    participant: Participant
    study: Study
    protocol: Protocol

    @property
    def steps(self) -> list[str]:
        return steps(self.protocol)

    @property
    def step(self) -> str:
        s = self.steps
        return s[min(self.participant.current_step, len(s) - 1)]

    @property
    def plan(self) -> list[TrialSpec]:
        return trial_plan(self.protocol, self.participant.condition, self.participant.id)

    def trial_spec(self) -> TrialSpec | None:
        if not self.step.startswith("trial:"):
            return None
        return self.plan[int(self.step.split(":")[1])]


def context(session: Session, participant: Participant) -> Context:
    study = session.get_one(Study, participant.study_id)
    return Context(participant, study, repo.study_protocol(study))


def actor(p: Participant) -> str:
    return f"participant:{p.id}"


def _event(
    session: Session,
    ctx: Context,
    action: str,
    payload: dict | None = None,
    trial_id: int | None = None,
) -> None:
    repo.log_event(
        session,
        actor(ctx.participant),
        action,
        study_id=ctx.study.id,
        participant_id=ctx.participant.id,
        trial_id=trial_id,
        payload=payload,
    )


def _trials(session: Session, ctx: Context, seq: int | None = None) -> list[Trial]:
    stmt = select(Trial).where(Trial.participant_id == ctx.participant.id)
    if seq is not None:
        stmt = stmt.where(Trial.seq == seq)
    return list(session.scalars(stmt.order_by(Trial.id)))


def view(session: Session, ctx: Context, *, live: bool = False) -> dict[str, Any]:
    """Everything the participant page needs to show the current step."""
    p, proto = ctx.participant, ctx.protocol
    sessions.refresh(session, ctx)  # a window that has closed meanwhile is recorded as missed
    out: dict[str, Any] = {
        "step": ctx.step,
        "step_index": p.current_step,
        "n_steps": len(ctx.steps),
        "status": p.status,
        "task": proto.task,
        "study": proto.name,
        "paused_by_experimenter": False,
    }
    if ctx.step == "consent":
        out["text"] = proto.texts.consent
    elif ctx.step == "instructions":
        out["text"] = proto.texts.instructions
    elif ctx.step == "controls":
        out["text"] = "Check your controls: the bars must follow your keys, pad or wheel."
    elif ctx.step == "questionnaire":
        out["items"] = [instruments.item_view(i) for i in proto.questionnaire]
    elif ctx.step == "debrief":
        out["text"] = proto.texts.debrief
        out["completion_code"] = p.completion_code
    elif ctx.step.startswith("session:"):  # the return step of a later session
        out["text"] = proto.texts.instructions
    out.update(sessions.view(session, ctx, p.code))
    spec = ctx.trial_spec()
    if spec is not None:
        attempts = _trials(session, ctx, spec.seq)
        running = [t for t in attempts if t.status == "running"]
        out["trial"] = {
            "id": running[-1].id if live and running else None,
            "seq": spec.seq,
            "k": spec.seq + 1,
            "n": len(ctx.plan),
            "phase": spec.phase,
            "phase_k": spec.phase_index + 1,
            "phase_n": spec.phase_trials,
            "attempt": len(attempts) + (0 if live else 1),
            "assistance": spec.assistance if proto.show_assistance else None,
            "time_limit_s": proto.trial.time_limit_s,
            "countdown_s": proto.trial.countdown_s,
            "interrupted_before": any(t.status == "interrupted" for t in attempts),
            "running": live,
        }
    done = [t for t in _trials(session, ctx) if t.status == "completed"]
    if done:
        last = done[-1]
        out["last_trial"] = {
            "seq": last.seq,
            "phase": last.phase,
            "end_reason": last.end_reason,
            "metrics": last.metrics or {},
        }
    return out


def complete_step(
    session: Session, ctx: Context, step: str, payload: dict[str, Any] | None = None
) -> None:
    """Complete the current non-trial step; trials end through `finish_trial`."""
    p = ctx.participant
    if (
        step != ctx.step
        or step.startswith("trial:")
        or step == "debrief"
        or p.status in ("withdrawn", "missed")
    ):  # a withdrawal (or a missed session that ends the study) ends the way through
        raise StepConflict(ctx.step)
    if step == "consent":
        if not (payload or {}).get("agree"):
            raise BadAnswer("consent must be given to continue")
        p.consent_at = clock.now(p)
        p.status = "active"
        sessions.start_first(session, ctx, p.consent_at)
    elif step == "questionnaire":
        _store_answers(session, ctx, (payload or {}).get("answers") or {})
    elif step == "controls":
        payload = {"device": str((payload or {}).get("device", "keyboard"))[:40]}
    elif step.startswith("session:"):  # only inside the session's window
        try:
            sessions.begin(session, ctx, clock.now(p))
        except sessions.NotOpen:
            raise StepConflict(ctx.step) from None
    p.current_step += 1
    if ctx.step == "debrief":
        p.status = "completed"
        p.finished_at = clock.now(p)
        p.completion_code = p.completion_code or secrets.token_hex(4).upper()
        sessions.finished(session, ctx)
    repo.touch(p)
    _event(session, ctx, f"step.{step}.done", payload if step != "questionnaire" else None)


def _named(item: Any) -> str:
    """An item as the participant knows it: by its prompt (as shown), not its id."""
    prompt = " ".join(item.prompt.split()) or item.id
    return f"“{prompt[:77] + '…' if len(prompt) > 80 else prompt}”"


def _store_answers(session: Session, ctx: Context, answers: dict[str, Any]) -> None:
    if not isinstance(answers, dict):
        raise BadAnswer("answers must be an object of item id to value")
    rows = []
    for item in ctx.protocol.questionnaire:
        if item.type == "nasa_tlx":  # six answers, one per subscale (instruments.py)
            try:
                rows += [
                    QuestionnaireResponse(participant_id=ctx.participant.id, item_id=i, value_num=v)
                    for i, v in instruments.tlx_values(item, answers)
                ]
            except ValueError as exc:
                raise BadAnswer(str(exc)) from None
            continue
        v = answers.get(item.id)
        if v is None or v == "":
            if item.required:
                raise BadAnswer(f"{_named(item)}: an answer is required")
            continue
        if item.type == "likert":
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not float(v).is_integer()
                or not 1 <= v <= item.scale
            ):
                raise BadAnswer(f"{_named(item)}: choose a value from 1 to {item.scale}")
            rows.append(
                QuestionnaireResponse(
                    participant_id=ctx.participant.id, item_id=item.id, value_num=float(v)
                )
            )
        else:
            if not isinstance(v, str) or len(v) > 5000:
                raise BadAnswer(f"{_named(item)}: text of at most 5000 characters")
            rows.append(
                QuestionnaireResponse(
                    participant_id=ctx.participant.id, item_id=item.id, value_text=v
                )
            )
    unknown = set(answers) - {
        a for i in ctx.protocol.questionnaire for a in instruments.answer_ids(i)
    }
    if unknown:
        raise BadAnswer(f"unknown items: {', '.join(sorted(map(str, unknown)))[:200]}")
    session.add_all(rows)


def start_trial(
    session: Session,
    ctx: Context,
    host: str | None = None,
    estimator: TrialEstimator | None = None,
) -> Trial:
    """Create the next attempt of the current trial step, running on app host `host` with the
    phi_zpd `estimator` (server/study/estimators.py: for_trial)."""
    spec = ctx.trial_spec()
    if spec is None:
        raise StepConflict(ctx.step)
    running = [t for t in _trials(session, ctx, spec.seq) if t.status == "running"]
    for t in running:  # a stale run (e.g. before a crash) cannot be resumed: interrupt it
        _interrupt(session, ctx, t, "superseded")
    attempt = len(_trials(session, ctx, spec.seq)) + 1
    trial = Trial(
        participant_id=ctx.participant.id,
        study_id=ctx.study.id,
        task=ctx.protocol.task,
        phase=spec.phase,
        phase_index=spec.phase_index,
        seq=spec.seq,
        attempt=attempt,
        assistance=spec.assistance,
        start_variant=spec.start_variant,
        status="running",
        started_at=clock.now(ctx.participant),
        host=host,
        session=spec.session,
        estimator_sha256=estimator.sha256 if estimator else None,
        estimator_version=estimator.version if estimator else None,
    )
    session.add(trial)
    session.flush()
    repo.touch(ctx.participant, host)
    _event(
        session,
        ctx,
        "trial.started",
        {
            "seq": spec.seq,
            "attempt": attempt,
            "assistance": spec.assistance,
            "estimator": estimator.sha256[:12] if estimator else None,
        },
        trial.id,
    )
    return trial


def _interrupt(session: Session, ctx: Context, trial: Trial, reason: str) -> None:
    trial.status, trial.end_reason = "interrupted", reason
    trial.ended_at = clock.now(ctx.participant)
    _event(session, ctx, "trial.interrupted", {"reason": reason}, trial.id)


def finish_trial(
    session: Session,
    trial_id: int,
    status: str,
    end_reason: str,
    metrics: dict[str, Any],
    actor_name: str = "system",
    ended_at: dt.datetime | None = None,
) -> bool:
    """Record a trial's end. Only a running trial can end, once: returns False (and changes
    nothing) when something else (an abort, a second end, this end's earlier attempt) got
    there first, so a repeated write is harmless. `ended_at`: when it ended, if it is
    recorded later (a held write)."""
    owner = session.scalar(
        select(Participant)
        .join(Trial, Trial.participant_id == Participant.id)
        .where(Trial.id == trial_id)
    )
    # on the participant's study clock (server/study/clock.py), like the trial's start
    ended_at = clock.at(ended_at or utcnow(), owner)
    matched = repo.rows_matched(
        session,
        update(Trial)
        .where(Trial.id == trial_id, Trial.status == "running")
        .values(status=status, end_reason=end_reason, metrics=metrics, ended_at=ended_at),
    )
    if matched != 1:
        return False
    trial = session.get_one(Trial, trial_id)
    session.refresh(trial)
    p = session.get_one(Participant, trial.participant_id)
    ctx = context(session, p)
    if status == "completed" and ctx.step == f"trial:{trial.seq}":
        p.current_step += 1
        sessions.after_trial(session, ctx, trial.session or 1, ended_at)
        if ctx.step == "debrief" and p.status == "active":  # no questionnaire: done here
            p.status, p.finished_at = "completed", ended_at
            p.completion_code = p.completion_code or secrets.token_hex(4).upper()
            sessions.finished(session, ctx)
    repo.log_event(
        session,
        actor_name,
        f"trial.{status}",
        study_id=trial.study_id,
        participant_id=p.id,
        trial_id=trial.id,
        payload={"end_reason": end_reason, "metrics": metrics},
        at=ended_at,
    )
    return True
