"""The experimenter's interventions: pause, resume, abort, exclude a participant or a trial,
change a condition, delete a participant's data. The admin API (server/api/admin.py) parses,
authorises and shapes the answer; what happens, and its audit entry, is here.

Each takes the `Live` registry where a running trial is concerned, the database url (None: the
configured one), the acting staff's audit name (`actor`, e.g. "experimenter:eve") and the
reason, writes one `intervention.*` (or `participant.deleted`) event with the reason, and tells
the dashboards (`live.broadcast`). Refusals are `Refused` subclasses carrying the message shown
to the experimenter.

Concurrency: rows change by one conditional statement each (server/storage/repo.py), and a
trial ends only through `engine.finish_trial`, which lets one end win; the abort's audit entry
says which. Two aborts of one participant take turns (a lock per participant, in this process)
and the second finds nothing running."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from server.storage import db, repo
from server.storage.models import Participant, Study, Trial
from server.study import engine, scrub
from server.study.live import Live

ABORT_WAIT_S = 10.0  # how long an abort waits for the stopped runner's end to be recorded
NOT_RUNNING = "no trial of this participant is running"


class Refused(Exception):
    """An intervention that was not done; the message says why."""


class NotFound(Refused):
    """No such participant or trial."""


class Conflict(Refused):
    """The state does not allow it (nothing running, excluded already, practice started)."""


class Invalid(Refused):
    """The request itself is wrong (unknown condition, wrong confirmation)."""


@dataclass(frozen=True)
class AbortResult:
    aborted: bool  # this abort ended the trial (False: it had ended by itself first)
    trial_id: int | None  # None: nothing was running
    outcome: str


class ParticipantLocks:
    """One lock per participant id, made on first use and kept (a few bytes each)."""

    def __init__(self, factory: Callable[[], threading.Lock] = threading.Lock) -> None:
        self._factory = factory
        self._guard = threading.Lock()
        self._locks: dict[int, threading.Lock] = {}

    def of(self, participant_id: int) -> threading.Lock:
        with self._guard:
            lock = self._locks.get(participant_id)
            if lock is None:
                lock = self._locks[participant_id] = self._factory()
            return lock


ABORT_LOCKS = ParticipantLocks()


def _participant(session: Session, participant_id: int) -> Participant:
    p = session.get(Participant, participant_id)
    if p is None:
        raise NotFound(f"no participant {participant_id}")
    return p


def _changed(live: Live, participant_id: int) -> None:
    live.broadcast({"type": "participant", "participant_id": participant_id})


def pause(
    live: Live, participant_id: int, actor: str, reason: str, url: str | None = None
) -> int | None:
    """Hold the running trial until the experimenter resumes it (the participant is told
    why); returns the trial's id."""
    return _hold(live, live.pause, "pause", participant_id, actor, reason, url)


def resume(
    live: Live, participant_id: int, actor: str, reason: str, url: str | None = None
) -> int | None:
    """Release the experimenter's hold (the runner counts down first); returns the trial's id."""
    return _hold(live, live.resume, "resume", participant_id, actor, reason, url)


def _hold(
    live: Live,
    apply: Callable[[int], bool],
    action: str,
    participant_id: int,
    actor: str,
    reason: str,
    url: str | None,
) -> int | None:
    ok = apply(participant_id)
    with db.session_scope(url) as s:
        p = _participant(s, participant_id)
        tid = repo.running_trial_id(s, participant_id)
        if not ok:
            raise Conflict(NOT_RUNNING)
        repo.log_event(
            s,
            actor,
            f"intervention.{action}",
            study_id=p.study_id,
            participant_id=participant_id,
            trial_id=tid,
            payload={"reason": reason},
        )
    _changed(live, participant_id)
    return tid


def abort(
    live: Live, participant_id: int, actor: str, reason: str, url: str | None = None
) -> AbortResult:
    """Interrupt the running trial (the participant's next attempt is a redo). Raises
    Conflict when nothing runs (the dashboards are told all the same: their row may be
    stale)."""
    out = _abort(live, participant_id, actor, reason, url)
    _changed(live, participant_id)
    if out.trial_id is None:
        raise Conflict(NOT_RUNNING)
    return out


def _abort(
    live: Live, participant_id: int, actor: str, reason: str, url: str | None
) -> AbortResult:
    """Abort whatever runs, under the participant's lock; nothing running is no error here."""
    with ABORT_LOCKS.of(participant_id):
        return _abort_locked(live, participant_id, actor, reason, url)


def _abort_locked(live: Live, pid: int, actor: str, reason: str, url: str | None) -> AbortResult:
    with db.session_scope(url) as s:
        p = _participant(s, pid)
        study_id, tid = p.study_id, repo.running_trial_id(s, pid)
    if tid is None:
        return AbortResult(False, None, "no trial running")
    stopped = live.abort(pid, reason="aborted")  # the runner's end goes through finish_trial
    deadline = time.monotonic() + ABORT_WAIT_S
    while stopped and time.monotonic() < deadline:  # until the end is recorded
        with db.session_scope(url) as s:
            if repo.trial_status(s, tid) != "running":
                break
        time.sleep(0.05)
    with db.session_scope(url) as s:
        if not stopped:  # no live runner (e.g. a stale row): end the row here, once
            engine.finish_trial(s, tid, "interrupted", "aborted", {}, actor_name=actor)
        t = s.get_one(Trial, tid)
        s.refresh(t)
        won = t.status == "interrupted" and t.end_reason == "aborted"
        outcome = "aborted" if won else f"the trial had already ended ({t.status}, {t.end_reason})"
        repo.log_event(
            s,
            actor,
            "intervention.abort",
            study_id=study_id,
            participant_id=pid,
            trial_id=tid,
            payload={"reason": reason, "won": won, "outcome": outcome, "trial_status": t.status},
        )
    return AbortResult(won, tid, outcome)


def exclude_participant(
    live: Live, participant_id: int, actor: str, reason: str, url: str | None = None
) -> None:
    """Exclude a participant from the analysis; a running trial is aborted."""
    with db.session_scope(url) as s:
        p = _participant(s, participant_id)
        if not repo.exclude_participant(s, participant_id, reason):
            raise Conflict("this participant is excluded already")
        repo.log_event(
            s,
            actor,
            "intervention.exclude_participant",
            study_id=p.study_id,
            participant_id=participant_id,
            payload={"reason": reason},
        )
    _abort(live, participant_id, actor, reason, url)
    _changed(live, participant_id)


def exclude_trial(
    live: Live, trial_id: int, actor: str, reason: str, url: str | None = None
) -> None:
    """Exclude one trial from the analysis."""
    with db.session_scope(url) as s:
        t = s.get(Trial, trial_id)
        if t is None:
            raise NotFound(f"no trial {trial_id}")
        if not repo.exclude_trial(s, trial_id, reason):
            raise Conflict("this trial is excluded already")
        repo.log_event(
            s,
            actor,
            "intervention.exclude_trial",
            study_id=t.study_id,
            participant_id=t.participant_id,
            trial_id=t.id,
            payload={"reason": reason},
        )
        pid = t.participant_id
    _changed(live, pid)


def change_condition(
    live: Live, participant_id: int, condition: str, actor: str, reason: str, url: str | None = None
) -> str:
    """Change the condition; refused once a practice (non-baseline) trial has started."""
    with db.session_scope(url) as s:
        p = _participant(s, participant_id)
        conditions = repo.study_protocol(s.get_one(Study, p.study_id)).conditions
        if condition not in conditions:
            raise Invalid(f"condition must be one of {', '.join(conditions)}")
        before = p.condition
        if not repo.set_condition_before_practice(s, participant_id, condition):
            raise Conflict("practice has started: the condition can no longer change")
        repo.log_event(
            s,
            actor,
            "intervention.change_condition",
            study_id=p.study_id,
            participant_id=participant_id,
            payload={"reason": reason, "from": before, "to": condition},
        )
    _changed(live, participant_id)
    return condition


def delete_participant(
    live: Live, participant_id: int, confirm: str, actor: str, reason: str, url: str | None = None
) -> dict[str, Any]:
    """Delete one participant on request once `confirm` is their code; a running trial is
    aborted first. Their row and everything of theirs go (server/study/scrub.py); the audit
    log keeps that it happened, by whom, why and in which arm (`participant.deleted`), and the
    staff's own entries about them without the link. Returns the counts ({trials, samples,
    decisions, answers, events, refits}) and `trial_ids`, the deleted trials."""
    with db.session_scope(url) as s:
        p = _participant(s, participant_id)
        if confirm.strip() != p.code:
            raise Invalid("type the participant's code to confirm")
    _abort(live, participant_id, actor, reason, url)
    with db.session_scope(url) as s:
        p = _participant(s, participant_id)
        study_id, condition = p.study_id, p.condition
        counts = scrub.scrub(s, participant_id, keep_row=False)  # server/study/scrub.py
        repo.log_event(
            s,
            actor,
            "participant.deleted",
            study_id=study_id,
            payload={
                "participant_id": participant_id,
                "reason": reason,
                "condition": condition,
                **scrub.public_counts(counts),
            },
        )
    scrub.compact(url)
    live.broadcast({"type": "deleted", "participant_id": participant_id, "study_id": study_id})
    return counts
