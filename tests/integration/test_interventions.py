"""The study layer's interventions (server/study/interventions.py) beyond what the admin API
tests reach: two aborts of one participant take turns, deterministically (the first is held
inside the live runner's stop while the second is seen waiting for the lock)."""

from __future__ import annotations

import threading
from typing import Any

import pytest
import sqlalchemy as sa

from server.storage import db, repo
from server.study import engine, interventions
from server.study.protocol import parse_protocol
from tests.integration.admin_support import PROTOCOL_YAML

WAIT_S = 10.0


class WatchedLock:
    """A lock that says when a second taker is waiting for it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.contended = threading.Event()

    def __enter__(self) -> WatchedLock:
        if not self._lock.acquire(blocking=False):
            self.contended.set()
            self._lock.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self._lock.release()


class FakeLive:
    """Live's side of an abort: its stop waits for `go`, then the runner's end is recorded."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.stops: list[int] = []
        self.inside, self.go = threading.Event(), threading.Event()
        self.messages: list[dict[str, Any]] = []

    def abort(self, participant_id: int, reason: str = "aborted") -> bool:
        self.stops.append(participant_id)
        self.inside.set()
        assert self.go.wait(WAIT_S)
        with db.session_scope(self.url) as s:
            tid = repo.running_trial_id(s, participant_id)
            engine.finish_trial(s, tid, "interrupted", reason, {}, actor_name="system")
        return True

    def broadcast(self, message: dict[str, Any]) -> None:
        self.messages.append(message)


def test_two_aborts_at_once_one_wins(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    url = sqlite_url
    with db.session_scope(url) as s:
        st = repo.create_study(s, parse_protocol(PROTOCOL_YAML, "admin.yaml"), PROTOCOL_YAML)
        p = repo.create_participants(s, st, 1)[0]
        ctx = engine.context(s, p)
        engine.complete_step(s, ctx, "consent", {"agree": True})
        engine.complete_step(s, ctx, "instructions")
        engine.complete_step(s, ctx, "controls", {"device": "test"})
        pid, tid = p.id, engine.start_trial(s, ctx).id
    locks = interventions.ParticipantLocks(WatchedLock)
    monkeypatch.setattr(interventions, "ABORT_LOCKS", locks)
    lock = locks.of(pid)
    live = FakeLive(url)
    results: dict[str, object] = {}

    def run(actor: str) -> None:
        try:
            results[actor] = interventions.abort(live, pid, actor, f"by {actor}", url)
        except interventions.Refused as exc:
            results[actor] = exc

    first = threading.Thread(target=run, args=("experimenter:eve",))
    first.start()
    assert live.inside.wait(WAIT_S)  # eve holds the lock, inside the runner's stop
    second = threading.Thread(target=run, args=("experimenter:eli",))
    second.start()
    assert lock.contended.wait(WAIT_S)  # eli waits for eve's turn
    live.go.set()
    first.join(WAIT_S)
    second.join(WAIT_S)
    assert results["experimenter:eve"] == interventions.AbortResult(True, tid, "aborted")
    assert isinstance(results["experimenter:eli"], interventions.Conflict)
    assert live.stops == [pid]  # the runner was stopped once
    with sa.create_engine(url).connect() as c:
        audit = list(
            c.execute(
                sa.text("select actor, trial_id from events where action = 'intervention.abort'")
            )
        )
    assert audit == [("experimenter:eve", tid)]
    with db.session_scope(url) as s:
        assert repo.trial_status(s, tid) == "interrupted"
    # both told the dashboards (the second's row may have been stale)
    assert live.messages == [{"type": "participant", "participant_id": pid}] * 2
