"""Panel participants on the database: the open link's place-finding and the identifiers a
link brings (the protocol side is `server/study/recruitment.py`).

The audit log records that identifiers were taken and under which names, never their values
(they point at a panel account); no log line carries them either."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Sequence
from urllib.parse import urlencode

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.config import get_settings
from server.storage import db, repo
from server.storage.models import Participant, Study
from server.study.recruitment import Recruitment, RecruitmentError

# Open-link arrivals of one app process take turns: two at once would read the same next
# assignment index. (Across hosts the unique (study_id, panel_pid) still gives one place per
# panel participant; see docs/protocols.md.)
_create_lock = threading.Lock()


class Limited(Exception):
    """A new place may not be made now (the open link's rate limits): retry after `wait_s`."""

    def __init__(self, wait_s: float) -> None:
        super().__init__(f"retry in {wait_s:.0f} s")
        self.wait_s = wait_s


def tombstone_pid(study: Study, pid: str) -> str:
    """What a deleted withdrawal keeps of its panel identifier (server/study/scrub.py): a hash
    keyed by the study's secret seed, so that the panel's link finds the end again while the
    identifier itself is gone."""
    digest = hashlib.sha256(f"psnlab-tombstone:{study.id}:{study.seed}:{pid}".encode())
    return TOMBSTONE_PREFIX + digest.hexdigest()


TOMBSTONE_PREFIX = "withdrawn:"


def _clash(session: Session, study_id: int, pid: str, but: int | None = None) -> int | None:
    study = session.get_one(Study, study_id)
    stmt = select(Participant.id).where(
        Participant.study_id == study_id,
        Participant.panel_pid.in_((pid, tombstone_pid(study, pid))),
    )
    if but is not None:
        stmt = stmt.where(Participant.id != but)
    return session.scalar(stmt)


def _keep(
    session: Session, p: Participant, rec: Recruitment, ids: dict[str, str], pid: str, how: str
) -> None:
    p.panel, p.panel_pid, p.panel_params = rec.panel, pid, ids
    repo.log_event(
        session,
        "system",
        "participant.panel_ids",
        study_id=p.study_id,
        participant_id=p.id,
        payload={"panel": rec.panel, "via": how, "params": sorted(ids)},
    )


def take_link_ids(
    session: Session, p: Participant, path: str, query: Sequence[tuple[str, str]]
) -> str | None:
    """A per-participant link opened with the panel's parameters: keep them (the first
    link's win; later ones are not stored again) and return the address without them, for a
    redirect (so they stay out of the page's address and history). None: nothing to do.
    Raises RecruitmentError for bad values, changing nothing."""
    rec = repo.study_protocol(p.study).recruitment
    if rec is None or not any(k in (rec.params or []) for k, _ in query):
        return None
    ids = rec.parse(query)
    if not p.panel_params:
        pid = rec.require_id(ids)
        if _clash(session, p.study_id, pid, but=p.id) is not None:
            raise RecruitmentError(
                f"this {rec.id_param} is already taking part with another link: please use that one"
            )
        _keep(session, p, rec, ids, pid, "participant_link")
    return path + page_query(rec, query)


def study_by_token(session: Session, token: str) -> Study | None:
    if not token or len(token) > 64:
        return None
    return session.scalar(select(Study).where(Study.link_token == token))


def page_query(rec: Recruitment | None, query: Sequence[tuple[str, str]]) -> str:
    """The query without the panel's parameters (the page's own, e.g. `dpr`), for /p/{code}."""
    rest = [(k, v) for k, v in query if rec is None or k not in (rec.params or [])]
    return f"?{urlencode(rest)}" if rest else ""


def places(session: Session, study_id: int) -> int:
    """The open link's places in use: participants who came with a panel identifier and are
    neither withdrawn nor excluded (the cap counts these; docs/protocols.md)."""
    return (
        session.scalar(
            select(func.count())
            .select_from(Participant)
            .where(
                Participant.study_id == study_id,
                Participant.panel_pid.is_not(None),
                Participant.status.not_in(("withdrawn", "excluded")),
            )
        )
        or 0
    )


def place_cap(rec: Recruitment) -> int:
    s = get_settings()
    return rec.place_cap(
        s.open_link_place_margin, s.open_link_place_margin_min, s.open_link_max_places
    )


def open_link(
    token: str,
    query: Sequence[tuple[str, str]],
    admit: Callable[[], None] | None = None,
) -> tuple[str | None, str]:
    """The participant code behind the study's open link for these panel parameters:
    (code, "found" | "created"), or (None, "unknown" | "closed" | "full"). The same panel
    identifier (in its panel's spelling) gets the same place back; a new one the next
    assignment (permuted blocks), unless the study holds its cap of places (`place_cap`).
    `admit()` is called before a place is made and may raise Limited (the rate limits).
    Raises RecruitmentError for missing or bad parameters, creating nothing."""
    with db.session_scope() as session:
        st = study_by_token(session, token)
        rec = repo.study_protocol(st).recruitment if st is not None else None
        if st is None or rec is None:
            return None, "unknown"
        ids = rec.parse(query)
        pid = rec.require_id(ids)
        study_id = st.id
        found = _clash(session, study_id, pid)
        if found is not None:
            return session.get_one(Participant, found).code, "found"
        if st.status != "open":
            return None, "closed"
        if places(session, study_id) >= place_cap(rec):
            return None, "full"
    if admit is not None:
        admit()
    try:
        with _create_lock, db.session_scope() as session:
            if (found := _clash(session, study_id, pid)) is not None:  # came in meanwhile
                return session.get_one(Participant, found).code, "found"
            if places(session, study_id) >= place_cap(rec):
                return None, "full"
            st = session.get_one(Study, study_id)
            p = repo.create_participants(session, st, 1, actor=f"open_link:{rec.panel}")[0]
            _keep(session, p, rec, ids, pid, "open_link")
            session.flush()  # the unique (study_id, panel_pid) speaks here, not at commit
            return p.code, "created"
    except IntegrityError:  # another host created their place first: that one is theirs
        with db.session_scope() as session:
            found = _clash(session, study_id, pid)
            if found is None:
                raise
            return session.get_one(Participant, found).code, "found"
