"""Return-visit reminders: who is due, the message to send them, the participants' e-mail
addresses (only where the protocol asks) and the optional SMTP sender.

The experimenter's day (`day(session, study_id, tz, now)`): per participant and later session,
whether they are due today (the window opens, or has opened, today in the experimenter's zone
and they have not started), overdue (open since an earlier day, not started), missed (the
window closed unused), in the session now, or upcoming; each due or overdue row carries a
copy-ready message (the protocol's `reminders.message`, times in the experimenter's zone).

Addresses (`contact_addresses`): given by the participant on their return page when the
protocol says `reminders.ask_email: true` (never stored otherwise: the endpoint refuses),
kept apart from the pseudonymous data (not in an export, the audit log or a log line; the
dashboard shows them masked), deleted as soon as no session is left to remind of (the
participant finished, missed the end, withdrew or was excluded), with the participant and with
the study (ON DELETE CASCADE), and at the participant's request.

The sender (`send_due`, `psnlab reminders send`, the dashboard's "Send"): SMTP configured by
settings (PSNLAB_SMTP_HOST, _PORT, _USERNAME, _PASSWORD, _FROM, _SECURITY); one reminder per
session and participant when its window is open (claimed with a conditional update first,
so two senders at once send it once); `send_one` for the dashboard's explicit resend."""

from __future__ import annotations

import datetime as dt
import re
import smtplib
import ssl
from dataclasses import dataclass
from email.message import EmailMessage
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from server.config import get_settings
from server.storage import repo
from server.storage.models import ContactAddress, Participant, ParticipantSession, Study
from server.study import clock, sessions
from server.study.schedule import aware

ADDRESS = re.compile(
    r"^[^@\s<>(),;:\"\[\]\\]{1,64}@[A-Za-z0-9](?:[A-Za-z0-9-]{0,62}[A-Za-z0-9])?"
    r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,62}[A-Za-z0-9])?)+$"
)
MAX_ADDRESS = 254
CATEGORIES = ("due", "overdue", "missed", "in_session", "upcoming")


class NotAsked(Exception):
    """The protocol does not ask for an address: nothing is stored."""


class BadAddress(ValueError):
    pass


class NotConfigured(RuntimeError):
    """No SMTP server in the settings."""


# -- addresses -------------------------------------------------------------------------------


def asks(protocol: Any) -> bool:
    return bool(protocol.reminders.ask_email) and protocol.n_sessions() > 1


def set_address(session: Session, ctx: sessions.Context, address: str) -> None:
    """Store (or replace) the participant's address; NotAsked where the protocol does not ask
    for one, BadAddress for something that is not an address."""
    if not asks(ctx.protocol):
        raise NotAsked()
    if not _remindable(ctx.participant):
        raise NotAsked()
    address = address.strip()
    if len(address) > MAX_ADDRESS or not ADDRESS.match(address):
        raise BadAddress("that does not look like an e-mail address")
    p = ctx.participant
    row = session.get(ContactAddress, p.id)
    if row is None:
        session.add(ContactAddress(participant_id=p.id, study_id=p.study_id, address=address))
    else:
        row.address = address
    repo.log_event(  # that one was given, never the address
        session,
        f"participant:{p.id}",
        "reminders.address_given",
        study_id=p.study_id,
        participant_id=p.id,
    )


def forget_address(session: Session, p: Participant, why: str) -> bool:
    gone = repo.rows_matched(
        session, delete(ContactAddress).where(ContactAddress.participant_id == p.id)
    )
    if gone:
        repo.log_event(
            session,
            f"participant:{p.id}" if why == "participant" else "system",
            "reminders.address_deleted",
            study_id=p.study_id,
            participant_id=p.id,
            payload={"why": why},
        )
    return bool(gone)


def has_address(session: Session, p: Participant) -> bool:
    return session.get(ContactAddress, p.id) is not None


def _remindable(p: Participant) -> bool:
    return p.status not in sessions.ENDED and not p.excluded


def prune(session: Session, study_id: int | None = None) -> int:
    """Delete the addresses of participants with no session left to remind of."""
    stmt = select(ContactAddress, Participant).join(
        Participant, Participant.id == ContactAddress.participant_id
    )
    if study_id is not None:
        stmt = stmt.where(ContactAddress.study_id == study_id)
    n = 0
    for _, p in session.execute(stmt).all():
        if not _remindable(p):
            n += forget_address(session, p, p.status if not p.excluded else "excluded")
    return n


def mask(address: str) -> str:
    """j***@example.org: enough to tell addresses apart on the dashboard."""
    local, _, domain = address.partition("@")
    return f"{local[:1]}***@{domain}"


def participant_view(session: Session, ctx: sessions.Context) -> dict[str, Any]:
    if not asks(ctx.protocol) or sessions.gate(ctx) is None:
        return {}
    return {"reminders": {"ask_email": True, "given": has_address(session, ctx.participant)}}


# -- the experimenter's day ------------------------------------------------------------------


def zone(name: str | None) -> ZoneInfo:
    try:
        return ZoneInfo(name or "UTC")
    except (ZoneInfoNotFoundError, ValueError):
        return ZoneInfo("UTC")


def _fmt(t: dt.datetime, tz: ZoneInfo) -> str:
    return t.astimezone(tz).strftime("%a %d %b %Y, %H:%M ") + (t.astimezone(tz).tzname() or "")


def message(
    study: Study, protocol: Any, number: int, rec: ParticipantSession, link: str, tz: ZoneInfo
) -> tuple[str, str]:
    """(subject, text) of the reminder for session `number`, times in `tz`."""
    spec = protocol.session_specs()[number - 1]
    opens, closes = aware(rec.opens_at), aware(rec.closes_at)
    assert opens is not None and closes is not None
    values = {
        "study": protocol.name,
        "session": spec.label(number),
        "session_number": number,
        "n_sessions": protocol.n_sessions(),
        "opens": _fmt(opens, tz),
        "closes": _fmt(closes, tz),
        "link": link,
    }
    return protocol.reminders.subject.format(**values), protocol.reminders.message.format(**values)


@dataclass
class Due:
    participant_id: int
    code: str
    condition: str
    session: int
    session_name: str
    category: str
    opens_at: dt.datetime | None
    closes_at: dt.datetime | None
    started_at: dt.datetime | None
    missed_at: dt.datetime | None
    reminded_at: dt.datetime | None
    reminders_sent: int
    address: str | None  # masked
    subject: str | None
    message: str | None


def categorise(
    rec: ParticipantSession, now: dt.datetime, day_start: dt.datetime, day_end: dt.datetime
) -> str | None:
    """due | overdue | missed | in_session | upcoming (None: done, nothing to do)."""
    if rec.status == "missed":
        return "missed"
    if rec.status == "started":
        return "in_session"
    if rec.status != "scheduled":
        return None
    opens, closes = aware(rec.opens_at), aware(rec.closes_at)
    if opens is None or closes is None:
        return None
    if now >= closes:
        return "missed"  # recorded by the sweep before the listing
    if opens >= day_end:
        return "upcoming"
    if opens >= day_start or now < opens:
        return "due"  # opens today (or has opened today)
    return "overdue"


def day(
    session: Session, study_id: int, tz_name: str | None, link: Any, now: dt.datetime | None = None
) -> tuple[list[Due], ZoneInfo]:
    """The experimenter's day for a study (later sessions only), after recording the missed
    windows and pruning addresses no longer needed. `link(code) -> str`."""
    sessions.sweep(session, study_id)
    prune(session, study_id)
    tz = zone(tz_name)
    study = session.get_one(Study, study_id)
    protocol = repo.study_protocol(study)
    rows = session.execute(
        select(ParticipantSession, Participant)
        .join(Participant, Participant.id == ParticipantSession.participant_id)
        .where(ParticipantSession.study_id == study_id, ParticipantSession.number > 1)
        .order_by(ParticipantSession.number, ParticipantSession.opens_at, Participant.id)
    ).all()
    addresses = {
        a.participant_id: a.address
        for a in session.scalars(select(ContactAddress).where(ContactAddress.study_id == study_id))
    }
    out = []
    for rec, p in rows:
        t = now or clock.now(p)
        local = t.astimezone(tz)
        start = local.replace(hour=0, minute=0, second=0, microsecond=0)
        end = start + dt.timedelta(days=1)
        cat = categorise(rec, t, start, end)
        if cat is None or (p.excluded and cat != "missed"):
            continue
        if p.status == "withdrawn":
            continue
        subject = text = None
        if cat in ("due", "overdue", "upcoming"):
            subject, text = message(study, protocol, rec.number, rec, link(p.code), tz)
        addr = addresses.get(p.id)
        out.append(
            Due(
                p.id,
                p.code,
                p.condition,
                rec.number,
                protocol.session_specs()[rec.number - 1].label(rec.number),
                cat,
                aware(rec.opens_at),
                aware(rec.closes_at),
                aware(rec.started_at),
                aware(rec.missed_at),
                aware(rec.reminded_at),
                rec.reminders_sent,
                mask(addr) if addr else None,
                subject,
                text,
            )
        )
    return out, tz


# -- the sender ------------------------------------------------------------------------------


def configured() -> bool:
    s = get_settings()
    return bool(s.smtp_host and s.smtp_from)


def send_mail(to: str, subject: str, text: str) -> None:
    """One message through the configured SMTP server (raises NotConfigured, or smtplib's and
    OSError's errors)."""
    s = get_settings()
    if not configured():
        raise NotConfigured("no SMTP server configured (PSNLAB_SMTP_HOST, PSNLAB_SMTP_FROM)")
    msg = EmailMessage()
    msg["From"], msg["To"], msg["Subject"] = s.smtp_from, to, subject
    msg["Auto-Submitted"] = "auto-generated"
    msg.set_content(text)
    context = ssl.create_default_context()
    smtp: smtplib.SMTP
    if s.smtp_security == "ssl":
        smtp = smtplib.SMTP_SSL(s.smtp_host, s.smtp_port, timeout=s.smtp_timeout_s, context=context)
    else:
        smtp = smtplib.SMTP(s.smtp_host, s.smtp_port, timeout=s.smtp_timeout_s)
    with smtp:
        smtp.ehlo()
        if s.smtp_security == "starttls":
            smtp.starttls(context=context)
            smtp.ehlo()
        if s.smtp_username:
            smtp.login(s.smtp_username, s.smtp_password)
        smtp.send_message(msg)


@dataclass
class SendResult:
    sent: int = 0
    failed: int = 0
    skipped: int = 0
    errors: list[str] | None = None


def _claim(session: Session, rec: ParticipantSession, now: dt.datetime) -> bool:
    """Take this session's reminder for sending (once; another sender loses)."""
    return (
        repo.rows_matched(
            session,
            update(ParticipantSession)
            .where(
                ParticipantSession.id == rec.id,
                ParticipantSession.reminders_sent == rec.reminders_sent,
            )
            .values(reminders_sent=rec.reminders_sent + 1, reminded_at=now),
        )
        == 1
    )


def send_one(
    session: Session, study_id: int, participant_id: int, number: int, link: Any, tz: str | None
) -> str:
    """The dashboard's "Send" for one row (a repeat sends again). Returns the masked address."""
    rec = sessions.record(session, participant_id, number)
    p = session.get(Participant, participant_id)
    addr = session.get(ContactAddress, participant_id)
    if rec is None or p is None or p.study_id != study_id:
        raise LookupError("no such session")
    if addr is None:
        raise LookupError("this participant gave no address")
    if rec.status != "scheduled" or not _remindable(p):
        raise LookupError("nothing to remind of: the session has started, ended or was missed")
    study = session.get_one(Study, study_id)
    subject, text = message(study, repo.study_protocol(study), number, rec, link(p.code), zone(tz))
    if not _claim(session, rec, clock.now(p)):
        raise LookupError("another reminder was being sent: try again")
    send_mail(addr.address, subject, text)
    repo.log_event(
        session,
        "system",
        "reminders.sent",
        study_id=study_id,
        participant_id=p.id,
        payload={"session": number, "how": "dashboard"},
    )
    return mask(addr.address)


def send_due(
    session_scope: Any,
    study_id: int | None,
    link: Any,
    tz: str | None = None,
    dry_run: bool = False,
) -> SendResult:
    """Send the reminder of every open window, once per participant and session, to those
    who gave an address (`psnlab reminders send`; cron it). Each send is its own transaction:
    claimed, sent, recorded; a failed send is released for the next run."""
    result = SendResult(errors=[])
    with session_scope() as s:
        studies = [study_id] if study_id is not None else list(s.scalars(select(Study.id)))
        todo: list[tuple[int, int, int]] = []
        for sid in studies:
            sessions.sweep(s, sid)
            prune(s, sid)
            for rec, p in s.execute(
                select(ParticipantSession, Participant)
                .join(Participant, Participant.id == ParticipantSession.participant_id)
                .join(ContactAddress, ContactAddress.participant_id == Participant.id)
                .where(
                    ParticipantSession.study_id == sid,
                    ParticipantSession.status == "scheduled",
                    ParticipantSession.reminders_sent == 0,
                )
            ).all():
                opens, closes = aware(rec.opens_at), aware(rec.closes_at)
                now = clock.now(p)
                if opens is not None and closes is not None and opens <= now < closes:
                    todo.append((sid, p.id, rec.number))
    for sid, pid, number in todo:
        if dry_run:
            result.skipped += 1
            continue
        try:
            with session_scope() as s:
                rec = sessions.record(s, pid, number)
                p = s.get_one(Participant, pid)
                addr = s.get(ContactAddress, pid)
                if rec is None or addr is None or rec.reminders_sent or not _remindable(p):
                    result.skipped += 1
                    continue
                study = s.get_one(Study, sid)
                protocol = repo.study_protocol(study)
                subject, text = message(study, protocol, number, rec, link(p.code), zone(tz))
                if not _claim(s, rec, clock.now(p)):
                    result.skipped += 1
                    continue
                send_mail(addr.address, subject, text)  # an error rolls the claim back
                repo.log_event(
                    s,
                    "system",
                    "reminders.sent",
                    study_id=sid,
                    participant_id=pid,
                    payload={"session": number, "how": "sender"},
                )
            result.sent += 1
        except (smtplib.SMTPException, OSError, NotConfigured) as exc:
            result.failed += 1
            assert result.errors is not None
            result.errors.append(f"participant {pid} session {number}: {exc.__class__.__name__}")
    return result
