"""A participant's withdrawal: the page's "Withdraw from the study", after a confirmation.

In order: the participant is marked `withdrawn` (committed first, so that no step or trial can
start meanwhile and the page shows only the final message), a running trial is ended through
the live session's abort path (`Live.abort`, end_reason `withdrawn`, status interrupted) and
its end recorded, then the protocol's data rule applies (`withdrawal.data`): `keep` keeps
everything; `delete` removes or scrubs every personal field (server/study/scrub.py): their
trials, samples, PSN decisions, answers, refits and own audit events go, and the participant
row stays only as a tombstone (status withdrawn, when, the arm; so the panel link or their own
link finds the final message again, and the study's flow counts stay true)."""

from __future__ import annotations

import logging
import time
from typing import Any

from sqlalchemy import select

from server.storage import db, repo
from server.storage.models import Participant, Trial, utcnow
from server.study import engine, scrub
from server.study.live import Live

log = logging.getLogger(__name__)
END_WAIT_S = 10.0  # how long a running trial's end may take to be recorded


class NotWithdrawable(Exception):
    """The link is not (or no longer) a participant's."""


def withdraw(live: Live, code: str, reason: str = "") -> dict[str, Any]:
    """Withdraw the participant of `code`; idempotent (a second call changes nothing).
    Returns what was done: {participant_id, data, already, trial_id, deleted}."""
    with db.session_scope() as session:
        p = repo.participant_by_code(session, code)
        if p is None:
            raise NotWithdrawable(code)
        pid, study_id = p.id, p.study_id
        if p.status == "withdrawn":
            return {"participant_id": pid, "already": True}
        ctx = engine.context(session, p)
        rule = ctx.protocol.withdrawal.data
        running = session.scalar(
            select(Trial.id)
            .where(Trial.participant_id == pid, Trial.status == "running")
            .order_by(Trial.id.desc())
        )
        step = ctx.step
        p.status, p.withdrawn_at = "withdrawn", utcnow()
        repo.log_event(
            session,
            engine.actor(p),
            "participant.withdrawn",
            study_id=study_id,
            participant_id=pid,
            trial_id=running,
            # the participant's own words are kept only where their data are
            payload={
                "step": step,
                "data": rule,
                **({"reason": reason[:500]} if rule == "keep" else {}),
            },
        )
    trial_id = _end_running(live, pid, running)
    deleted = _delete_data(pid) if rule == "delete" else None
    log.info(
        "participant withdrew",
        extra={"fields": {"participant_id": pid, "data": rule, "trial_id": trial_id}},
    )
    live.broadcast({"type": "participant", "participant_id": pid, "status": "withdrawn"})
    return {
        "participant_id": pid,
        "already": False,
        "data": rule,
        "trial_id": trial_id,
        "deleted": deleted,
    }


def _end_running(live: Live, pid: int, running: int | None) -> int | None:
    """End the running trial through the live session (its runner stops, flushes its samples
    and records the end, once); a row left running without a live runner (a crash) is ended
    here. Waits until the end is recorded: the data rule must see the final rows."""
    if running is None:
        return None
    s = live.sessions.get(pid)
    stopped = False
    if s is not None:
        with s.start_lock:  # not while a start of theirs is half-way
            stopped = live.abort(pid, reason="withdrawn")
    deadline = time.monotonic() + END_WAIT_S
    while stopped and time.monotonic() < deadline:  # an observed state, not a fixed wait
        with db.session_scope() as session:
            if session.scalar(select(Trial.status).where(Trial.id == running)) != "running":
                break
        time.sleep(0.05)
    with db.session_scope() as session:
        if session.scalar(select(Trial.status).where(Trial.id == running)) == "running":
            engine.finish_trial(
                session, running, "interrupted", "withdrawn", {}, actor_name=f"participant:{pid}"
            )
    return running


def _delete_data(pid: int) -> dict[str, Any]:
    """The `delete` rule: everything of theirs but the tombstone (server/study/scrub.py);
    the counts (and `trial_ids`, the deleted trials) are returned and audited."""
    with db.session_scope() as session:
        counts = scrub.scrub(session, pid, keep_row=True)
        p = session.get_one(Participant, pid)
        repo.log_event(
            session,
            engine.actor(p),
            "participant.withdrawal_data_deleted",
            study_id=p.study_id,
            participant_id=pid,
            payload=scrub.public_counts(counts),
        )
    scrub.compact()
    return counts


def final_view(p: Participant, message: str, urls: dict[str, Any]) -> dict[str, Any]:
    """The participant page's state after a withdrawal: the final message only."""
    return {
        "step": "withdrawn",
        "step_index": p.current_step,
        "n_steps": p.current_step + 1,
        "status": "withdrawn",
        "withdrawn": True,
        "text": message,
        "study": p.study.name,
        "task": p.study.task,
        "excluded": p.excluded,
        "view_url": None,
        "paused_by_experimenter": False,
        **urls,
    }
