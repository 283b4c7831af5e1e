"""Sessions of a protocol: the timing rules (pure: the standard library; the `sessions:`
section's model is protocol.py's SessionSpec, the records on the database
server/study/sessions.py).

A protocol may group its phases into sessions, e.g. day 1 (baseline, practice, evaluation),
day 2 (practice, evaluation) and day 7 (a retention evaluation). Session 1 begins when the
participant consents. Every later session k opens `opens_after_h` hours after session k - 1
ended (its last trial) and stays open for `window_h` hours: before that the participant's link
says when to come back, inside it starts session k, after it the session is missed
(`if_missed`: `end` the participation there, or `continue` with the next session, scheduled
from the missed window's close). A protocol without `sessions:` is one session.

Times are instants in UTC (aware datetimes); the participant page shows them in the
participant's zone and the dashboard in the experimenter's."""

from __future__ import annotations

import datetime as dt
from typing import Protocol

MAX_SESSIONS = 20
MAX_HOURS = 24 * 366  # a year: anything longer is a typo


class Timing(Protocol):
    """What the timing rules read of a session (protocol.SessionSpec)."""

    opens_after_h: float | None
    window_h: float | None


def aware(t: dt.datetime | None) -> dt.datetime | None:
    """A stored instant as an aware UTC datetime (SQLite hands back naive UTC datetimes)."""
    if t is None:
        return None
    return t if t.tzinfo else t.replace(tzinfo=dt.UTC)


def window(spec: Timing, previous_end: dt.datetime) -> tuple[dt.datetime, dt.datetime]:
    """(opens_at, closes_at) of a session whose previous session ended at `previous_end`."""
    opens = previous_end + dt.timedelta(hours=spec.opens_after_h or 0.0)
    return opens, opens + dt.timedelta(hours=spec.window_h or 0.0)


def state(opens_at: dt.datetime, closes_at: dt.datetime, now: dt.datetime) -> str:
    """waiting (before the window) | open | closed (after it)."""
    if now < opens_at:
        return "waiting"
    return "open" if now < closes_at else "closed"


def _ics_time(t: dt.datetime) -> str:
    return t.astimezone(dt.UTC).strftime("%Y%m%dT%H%M%SZ")


def _ics_text(s: str) -> str:
    """RFC 5545 TEXT: backslash, semicolon, comma and newlines escaped."""
    return s.replace("\\", "\\\\").replace(";", "\\;").replace(",", "\\,").replace("\n", "\\n")


def _fold(line: str) -> str:
    """Lines longer than 75 octets are folded (RFC 5545, 3.1)."""
    raw = line.encode("utf-8")
    if len(raw) <= 75:
        return line
    parts: list[str] = []
    start = 0
    while start < len(raw):
        end = min(start + (75 if not parts else 74), len(raw))
        while end < len(raw) and (raw[end] & 0xC0) == 0x80:  # never split a character
            end -= 1
        parts.append(raw[start:end].decode("utf-8"))
        start = end
    return "\r\n ".join(parts)


def calendar(
    *,
    uid: str,
    summary: str,
    description: str,
    url: str,
    opens_at: dt.datetime,
    closes_at: dt.datetime,
    duration: dt.timedelta,
    stamp: dt.datetime,
) -> str:
    """An iCalendar file (RFC 5545) with one event: the session's start at `opens_at`, lasting
    `duration` (the session's expected length, within the window), with the window's close in
    its description, the participant's link as its URL and a reminder at the start."""
    end = min(opens_at + duration, closes_at)
    lines = [
        "BEGIN:VCALENDAR",
        "VERSION:2.0",
        "PRODID:-//PSN Lab//sessions//EN",
        "CALSCALE:GREGORIAN",
        "METHOD:PUBLISH",
        "BEGIN:VEVENT",
        f"UID:{uid}",
        f"DTSTAMP:{_ics_time(stamp)}",
        f"DTSTART:{_ics_time(opens_at)}",
        f"DTEND:{_ics_time(end)}",
        f"SUMMARY:{_ics_text(summary)}",
        f"DESCRIPTION:{_ics_text(description)}",
        f"URL:{url}",
        "BEGIN:VALARM",
        "ACTION:DISPLAY",
        f"DESCRIPTION:{_ics_text(summary)}",
        "TRIGGER:PT0M",
        "END:VALARM",
        "END:VEVENT",
        "END:VCALENDAR",
    ]
    return "\r\n".join(_fold(x) for x in lines) + "\r\n"
