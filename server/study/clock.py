"""The study clock: the one seam through which the platform asks what time it is for a
participant's schedule — when a session ended, opens and closes, whether a window was missed,
when a trial started and ended, who is due today.

    clock.now(participant=None) = the real UTC time
                                  + settings.clock_offset_s         (PSNLAB_CLOCK_OFFSET_S)
                                  + the number in settings.clock_file (PSNLAB_CLOCK_FILE)
                                  + participant.clock_offset_s       (bot participants only)

- `PSNLAB_CLOCK_OFFSET_S` shifts a whole deployment (a rehearsal of a study over days).
- `PSNLAB_CLOCK_FILE` names a file holding one number of seconds, re-read whenever the file
  changes (its modification time and size): a test moves a running server's clock by writing
  it (`write_offset`), without restarting it and without waiting.
- A bot participant's own offset (`participants.clock_offset_s`, moved forward only, by the
  bot through `POST /api/p/{code}/clock`, which only bot sessions may use, like their time
  scale): `psnlab simulate` lets each simulated participant come back a day or a week later
  in no time while the others drive, each on their own clock.

Everything else (the 60 Hz tick, leases, back-offs, the audit log's stamps) keeps the real
clock. `at(real, participant)` puts a real instant on the participant's clock (a trial's end
measured by the live layer)."""

from __future__ import annotations

import datetime as dt
import logging
import os
import threading
from pathlib import Path
from typing import Any

from server.config import get_settings

log = logging.getLogger(__name__)
_lock = threading.Lock()
_file_cache: dict[str, tuple[tuple[int, int, int], float]] = {}


def real_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _file_offset(path: str) -> float:
    try:
        st = os.stat(path)
    except OSError:
        return 0.0
    key = (st.st_ino, st.st_mtime_ns, st.st_size)
    with _lock:
        cached = _file_cache.get(path)
        if cached is not None and cached[0] == key:
            return cached[1]
    try:
        text = Path(path).read_text().strip()
        value = float(text) if text else 0.0
    except (OSError, ValueError):
        log.warning("clock file unreadable; its last value stays", extra={"fields": {"path": path}})
        return cached[1] if cached is not None else 0.0
    with _lock:
        _file_cache[path] = (key, value)
    return value


def offset_s(participant: Any = None) -> float:
    """Seconds this clock is ahead of the real time (for `participant`, if given)."""
    s = get_settings()
    total = float(s.clock_offset_s)
    if s.clock_file:
        total += _file_offset(s.clock_file)
    if participant is not None:
        total += float(getattr(participant, "clock_offset_s", 0.0) or 0.0)
    return total


def now(participant: Any = None) -> dt.datetime:
    """The study clock's now (aware, UTC), on `participant`'s clock if given."""
    return real_now() + dt.timedelta(seconds=offset_s(participant))


def at(real: dt.datetime, participant: Any = None) -> dt.datetime:
    """A real instant (aware UTC) on the study clock (of `participant`)."""
    if real.tzinfo is None:
        real = real.replace(tzinfo=dt.UTC)
    return real + dt.timedelta(seconds=offset_s(participant))


def write_offset(path: str | Path, seconds: float) -> None:
    """Set a clock file's offset (atomically: a reader sees the old number or the new one)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(f"{float(seconds)!r}\n")
    os.replace(tmp, path)
