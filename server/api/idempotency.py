"""Request keys for the dashboard's creating actions (links, accounts, studies), so that a double
click or a retried request creates one thing, not two.

The client sends a key with the request (`Idempotency-Key` header, or the `idempotency_key`
field of a server-rendered form): one key per intent, made when the form is shown and renewed
after a success. The server remembers each account's keys for `TTL_S` and answers a repeat with
the first answer instead of running the action again; a repeat that arrives while the first is
still running waits for it. Only successes are remembered: after a failure (closed study,
invalid protocol, ...) the same key may try again. A key sent again with a different request
(other study, other number of links, other file) is refused with 422.

The keys live in the app's memory (`app.state.idempotency`): the platform serves from one
process (server/commands.py), and a restart forgets them, which only matters for a request
repeated across the restart."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, TypeVar

from fastapi import Header, HTTPException, Request

TTL_S = 600.0  # how long a key is remembered
WAIT_S = 60.0  # how long a repeat waits for the first request with its key
MAX_KEYS = 10_000  # the oldest are forgotten first beyond this
KEY_PATTERN = r"^[A-Za-z0-9_.:-]{8,128}$"
HEADER = "Idempotency-Key"
FORM_FIELD = "idempotency_key"
REPLAYED_HEADER = "Idempotent-Replayed"

T = TypeVar("T")

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias=HEADER,
        pattern=KEY_PATTERN,
        description="A key made once per intended action (8-128 of A-Z a-z 0-9 _ . : -): a repeat "
        "of the request with the same key gets the first answer and creates nothing.",
    ),
]


@dataclass
class _Entry:
    fingerprint: str
    expires: float
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool = False
    answer: Any = None


class IdempotencyStore:
    """The remembered keys of one app, by (account, key)."""

    def __init__(
        self, ttl_s: float = TTL_S, wait_s: float = WAIT_S, max_keys: int = MAX_KEYS
    ) -> None:
        self.ttl_s, self.wait_s, self.max_keys = ttl_s, wait_s, max_keys
        self._lock = threading.Lock()
        self._entries: dict[tuple[int, str], _Entry] = {}

    def run(
        self, owner: int, key: str | None, fingerprint: str, action: Callable[[], T]
    ) -> tuple[T, bool]:
        """(the answer of `action`, whether it is a replay). Without a key, `action` runs."""
        if key is None:
            return action(), False
        slot = (owner, key)
        while True:
            with self._lock:
                self._forget_old(time.monotonic())
                found = self._entries.get(slot)
                mine = found is None
                if found is None:
                    found = self._entries[slot] = _Entry(fingerprint, time.monotonic() + self.ttl_s)
            entry = found
            if mine:
                break
            if entry.fingerprint != fingerprint:
                raise HTTPException(422, f"this {HEADER} was used for a different request")
            if not entry.done.wait(self.wait_s):
                raise HTTPException(409, "the first request with this key is still running")
            if entry.ok:
                return entry.answer, True
            # the first attempt failed and forgot the key: this one tries again
        try:
            answer = action()
        except BaseException:
            with self._lock:
                self._entries.pop(slot, None)
            entry.done.set()
            raise
        entry.answer, entry.ok = answer, True
        entry.done.set()
        return answer, False

    def _forget_old(self, now: float) -> None:
        for slot in [s for s, e in self._entries.items() if e.expires < now and e.done.is_set()]:
            del self._entries[slot]
        while len(self._entries) > self.max_keys:  # insertion order: the oldest first
            del self._entries[next(iter(self._entries))]


def new_key() -> str:
    """A fresh key, for a server-rendered form (one per rendering)."""
    return secrets.token_urlsafe(16)


_create_lock = threading.Lock()


def store(request: Request) -> IdempotencyStore:
    """The app's store, made on first use."""
    state = request.app.state
    with _create_lock:
        if getattr(state, "idempotency", None) is None:
            state.idempotency = IdempotencyStore()
        return state.idempotency
