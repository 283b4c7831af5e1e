"""Deletion that deletes: a participant's data removed or irreversibly scrubbed, leaving a
minimal tombstone (docs/reliability.md, "Deletion").

`scrub(session, participant_id, keep_row=...)` is the one place a participant's data goes,
for a withdrawal under `withdrawal: {data: delete}` (server/study/withdrawal.py: the row stays
as the tombstone, so that their link and the panel's link find the end again) and for an
experimenter's delete (server/study/interventions.py: the row goes too). It removes:

- their trials, samples, PSN decisions, questionnaire answers and client conditions (with the
  trials), the phi_zpd refits made from their data (`zpd_artifacts.participant_id`), and
  their rows in every other table that refers to them (`participant_id`: e.g. their sessions
  and a reminder address);
- their own audit events (actor the participant, or the system on their behalf: steps and
  their payloads, the system check with its device details, client conditions, trial starts,
  pauses and ends, panel identifiers): deleted, except `participant.withdrawn`, which keeps
  only `{step, data}` (not the participant's free-text reason); the staff's actions about them
  (`experimenter:*`: interventions, replays) stay, without links to deleted trials;
- on the kept row, every field the participant or their machine supplied or that describes
  them beyond the tombstone: the system check, the panel's parameters, consent and
  last-seen times, the app host, the completion code, an exclusion reason, a refit; the
  panel identifier is replaced by a keyed hash (`panel.tombstone_pid`).

The tombstone is the row's id, study, condition (the arm), assignment position, status
`withdrawn`, `withdrawn_at`, `created_at`, the step reached, and the panel's name; plus the
events `participant.withdrawn` and `participant.withdrawal_data_deleted` (or, for an
experimenter's delete, `participant.deleted` with its reason and the arm).

On SQLite the deleting transaction runs with `PRAGMA secure_delete` (freed space is zeroed in
the file) and the WAL is checkpointed afterwards (`compact`), so that no copy of the data
stays in the database file. PostgreSQL keeps dead row versions until vacuum reuses them."""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import delete, func, select, text, update
from sqlalchemy.orm import Session

from server.config import get_settings
from server.storage import db, repo
from server.storage.models import (
    Base,
    Event,
    Participant,
    PsnDecision,
    Sample,
    Study,
    Trial,
    ZpdArtifact,
)
from server.study import panel

log = logging.getLogger(__name__)

# Events of the participant kept by a deletion, and what of their payload stays (None: all
# of it; these payloads are made of counts, enumerations and staff text only).
KEPT_EVENTS: dict[str, tuple[str, ...] | None] = {
    "participant.withdrawn": ("step", "data"),
    "participant.withdrawal_data_deleted": None,
}
STAFF_ACTOR = "experimenter:"
# Tables whose rows of the participant this module treats one by one; every other table with
# a `participant_id` referring to participants loses the participant's rows.
HANDLED = frozenset({"participants", "events", "zpd_artifacts"})
COUNT_NAMES = {"trials": "trials", "questionnaire_responses": "answers"}


def _count(session: Session, model: Any, *where: Any) -> int:
    return session.scalar(select(func.count()).select_from(model).where(*where)) or 0


def scrub(session: Session, participant_id: int, *, keep_row: bool) -> dict[str, Any]:
    """Delete or scrub participant `participant_id`'s data (module docstring); the row stays
    as the tombstone with `keep_row`, else it is deleted. Returns the counts, and the ids of
    the deleted trials (`trial_ids`, for the caller's in-memory replays)."""
    pid = participant_id
    p = session.get_one(Participant, pid)
    sqlite = session.get_bind().dialect.name == "sqlite"
    if sqlite:  # freed pages and cells are zeroed, not left readable in the file
        session.execute(text("PRAGMA secure_delete = ON"))
    tids = list(session.scalars(select(Trial.id).where(Trial.participant_id == pid)))
    counts: dict[str, Any] = {"trials": len(tids), "samples": 0, "decisions": 0}
    # Explicit deletes (not only ON DELETE CASCADE): the same on every database.
    if tids:
        counts["samples"] = _count(session, Sample, Sample.trial_id.in_(tids))
        counts["decisions"] = _count(session, PsnDecision, PsnDecision.trial_id.in_(tids))
        session.execute(delete(Sample).where(Sample.trial_id.in_(tids)))
        session.execute(delete(PsnDecision).where(PsnDecision.trial_id.in_(tids)))
    deleted_events = 0
    for ev in session.scalars(select(Event).where(Event.participant_id == pid)):
        if ev.actor.startswith(STAFF_ACTOR):
            ev.trial_id = None
        elif ev.action in KEPT_EVENTS:
            keys = KEPT_EVENTS[ev.action]
            if keys is not None and isinstance(ev.payload, dict):
                ev.payload = {k: ev.payload[k] for k in keys if k in ev.payload}
            ev.trial_id = None
        else:
            session.delete(ev)
            deleted_events += 1
    if tids:  # staff events about their trials that name no participant
        session.execute(update(Event).where(Event.trial_id.in_(tids)).values(trial_id=None))
    counts["events"] = deleted_events
    p.estimator_sha256 = None
    counts["refits"] = repo.rows_matched(
        session, delete(ZpdArtifact).where(ZpdArtifact.participant_id == pid)
    )
    session.flush()
    # Every other table that refers to the participant (trials, answers, and whatever a
    # later table keeps of theirs: sessions, contact addresses), dependents first.
    for table in reversed(Base.metadata.sorted_tables):
        col = table.c.get("participant_id")
        if table.name in HANDLED or col is None:
            continue
        if not any(fk.column.table.name == Participant.__tablename__ for fk in col.foreign_keys):
            continue
        n = repo.rows_matched(session, delete(table).where(col == pid))
        counts[COUNT_NAMES.get(table.name, table.name)] = n
    if keep_row:
        _tombstone(session, p)
    else:
        session.execute(
            update(Event).where(Event.participant_id == pid).values(participant_id=None)
        )
        session.execute(delete(Participant).where(Participant.id == pid))
    session.flush()
    if sqlite:
        session.execute(text("PRAGMA secure_delete = FAST"))  # every connection's (dbapi)
    counts["trial_ids"] = tids
    return counts


def _tombstone(session: Session, p: Participant) -> None:
    """What stays of a deleted withdrawal's row (module docstring)."""
    if p.panel_pid and not p.panel_pid.startswith(panel.TOMBSTONE_PREFIX):
        p.panel_pid = panel.tombstone_pid(session.get_one(Study, p.study_id), p.panel_pid)
    p.panel_params = None
    p.system_check = None
    p.consent_at = None
    p.last_seen_at = None
    p.finished_at = None
    p.host = None
    p.completion_code = None
    p.exclusion_reason = None


def compact(url: str | None = None) -> None:
    """After a deletion on SQLite: fold the WAL into the database file and empty it, so that
    no older copy of the deleted pages stays in the WAL (a busy reader only delays this to
    SQLite's next checkpoint)."""
    eng = db.engine_for(url or get_settings().database_url)
    if eng.dialect.name != "sqlite":
        return
    try:
        with eng.connect() as conn:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
    except Exception as exc:  # never fails the deletion, which is committed
        log.warning("WAL checkpoint after a deletion failed: %s", exc)


def public_counts(counts: dict[str, Any]) -> dict[str, int]:
    """The counts without the trial ids (for audit payloads and answers)."""
    return {k: v for k, v in counts.items() if k != "trial_ids"}
