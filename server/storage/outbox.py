"""Held writes: the trial lifecycle writes (a trial's end with its event and PSN decisions)
that must survive a database outage, like samples do.

A write is a function that opens its own transaction and is idempotent (e.g. a conditional
update keyed by trial), so that repeating it after an unclear commit changes nothing. One
thread applies them in submission order; an error of a store that is away or cannot write
(`db.unavailable`) keeps the write at the head and retries it with back-off; any other error
drops it (logged), as it would fail forever and hold up those behind it. The queue lives in
the app's memory: a graceful stop drains it (`close`), a crash loses what is held (those
trials are then marked `server_restart` at the next start, like any cut trial)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from server.storage import db

log = logging.getLogger(__name__)


@dataclass(eq=False)
class Held:
    key: str  # e.g. "trial:12:end": a key is queued at most once
    owner: str | None  # whose it is (a participant code): their requests wait for it
    write: Callable[[], Any]
    queued_at: float = field(default_factory=time.monotonic)
    attempts: int = 0
    error: str | None = None  # of the last failed attempt
    result: Any = None
    dropped: bool = False  # failed with an error retrying cannot fix
    done: threading.Event = field(default_factory=threading.Event)

    def wait(self, timeout: float | None = None) -> bool:
        """True once applied (or dropped)."""
        return self.done.wait(timeout)


class Outbox:
    def __init__(self, min_backoff: float = 0.1, max_backoff: float = 2.0) -> None:
        self.min_backoff, self.max_backoff = min_backoff, max_backoff
        self._queue: deque[Held] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self.last_error: str | None = None  # None after a success
        self._thread = threading.Thread(target=self._run, name="held-writes", daemon=True)
        self._thread.start()

    def submit(self, key: str, write: Callable[[], Any], owner: str | None = None) -> Held:
        with self._cond:
            for h in self._queue:
                if h.key == key:
                    return h
            h = Held(key, owner, write)
            self._queue.append(h)
            self._cond.notify_all()
            return h

    def held(self, owner: str | None = None) -> list[Held]:
        """The writes not yet applied (of one owner)."""
        with self._cond:
            return [h for h in self._queue if owner is None or h.owner == owner]

    def kick(self) -> None:
        """Retry now rather than at the end of the back-off (the store looks back)."""
        with self._cond:
            self._cond.notify_all()

    def wait_idle(self, owner: str | None, timeout: float) -> bool:
        """Wait until no write of `owner` is held; False at the timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            self._cond.notify_all()
            while any(owner is None or h.owner == owner for h in self._queue):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def _run(self) -> None:
        backoff = self.min_backoff
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                head = self._queue[0]
            head.attempts += 1
            try:
                head.result = head.write()
            except Exception as exc:
                if db.unavailable(exc):
                    head.error = self.last_error = db.reason(exc)
                    if head.attempts == 1 or head.attempts % 20 == 0:
                        log.warning(
                            "write %s held (attempt %d): %s", head.key, head.attempts, head.error
                        )
                    with self._cond:
                        self._cond.wait(backoff)  # a kick or a new write ends it early
                    backoff = min(backoff * 2, self.max_backoff)
                    continue
                log.exception("write %s dropped after %d attempts", head.key, head.attempts)
                head.dropped = True
            else:
                self.last_error = None
                if head.attempts > 1:
                    log.info(
                        "held write %s applied after %d attempts, %.1f s",
                        head.key,
                        head.attempts,
                        time.monotonic() - head.queued_at,
                    )
            backoff = self.min_backoff
            with self._cond:
                self._queue.popleft()
                head.done.set()
                self._cond.notify_all()

    def close(self, timeout: float = 10.0) -> bool:
        """Drain for up to `timeout` s, then stop; True when nothing was left."""
        ok = self.wait_idle(None, timeout)
        with self._cond:
            left = [h.key for h in self._queue]
            self._stop = True
            self._cond.notify_all()
        if left:
            log.error("held writes lost at shutdown: %s", ", ".join(left))
        self._thread.join(timeout=5.0)
        return ok
