"""A trial's end survives a store that cannot write: held in order, retried, written once with
its real end reason and metrics; meanwhile the participant API answers 503 with Retry-After
and /health says the store cannot write. The SQLite fault is a file the OS refuses to write
(`chattr +i` on the database and its WAL: root only, else skipped); PostgreSQL's is in
test_db_outage.py."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, make_url, select, text
from sqlalchemy.exc import DBAPIError, OperationalError

from server.config import Settings, get_settings
from server.storage import db, repo
from server.storage.models import Event, Participant, PsnDecision, Sample, Trial
from server.storage.outbox import Outbox
from server.study import engine
from server.study.live import Live
from server.study.plan import steps
from server.study.protocol import load_protocol
from server.testing.tempserver import TempPostgres
from tests.support.waiting import wait_until

PROTOCOL = "tests/data/outage_racing.yaml"


def _away() -> OperationalError:
    return OperationalError("UPDATE trials ...", {}, Exception("server closed the connection"))


def test_outbox_holds_retries_in_order_and_drops_what_cannot_succeed() -> None:
    box = Outbox(min_backoff=0.01, max_backoff=0.05)
    away, done = [True], []

    def end_1() -> bool:
        if away[0]:
            raise _away()
        done.append("end:1")
        return True

    def bad() -> None:
        raise ValueError("a row the database will never take")

    a = box.submit("trial:1:end", end_1, owner="p1")
    assert box.submit("trial:1:end", lambda: done.append("again"), owner="p1") is a  # once
    b = box.submit("trial:2:end", bad, owner="p2")
    c = box.submit("trial:3:end", lambda: done.append("end:3"), owner="p1")
    assert not box.wait_idle("p1", 0.3)  # held while the store is away, in order
    assert done == [] and a.attempts >= 2 and "server closed" in (box.last_error or "")
    assert [h.key for h in box.held()] == ["trial:1:end", "trial:2:end", "trial:3:end"]
    away[0] = False
    assert box.wait_idle("p1", 5.0) and c.wait(1.0) and b.wait(1.0)
    assert done == ["end:1", "end:3"] and a.result is True
    assert b.dropped and not a.dropped and not c.dropped
    assert box.last_error is None and not box.held()
    assert box.close(1.0)


def _participant_at_first_trial(url: str) -> tuple[int, str]:
    proto, text = load_protocol(PROTOCOL)
    with db.session_scope(url) as s:
        study = repo.create_study(s, proto, text, seed=1)
        (p,) = repo.create_participants(s, study, 1)
        p.status, p.current_step = "active", steps(proto).index("trial:0")
        return p.id, p.code


def _utc(t: dt.datetime) -> dt.datetime:
    return t.astimezone(dt.UTC) if t.tzinfo else t.replace(tzinfo=dt.UTC)


def test_a_repeated_end_write_changes_nothing(db_url: str) -> None:
    """The retried write after an unclear commit: one end, one event, the decisions once, the
    participant moved on once; the time is the trial's end, not the write's."""
    pid, _ = _participant_at_first_trial(db_url)
    with db.session_scope(db_url) as s:
        p = s.get(Participant, pid)
        tid = engine.start_trial(s, engine.context(s, p)).id
    decisions = [
        {
            "tick": k,
            "t": k / 60,
            "chosen": 1,
            "alpha": 0.1,
            "phi_mean": [0.2, 0.4],
            "reward": [1.0, 0.0],
            "j": [0.5, None],
            "goals": [[1, 2], [3, 4]],
            "ids": [7, 8],
        }
        for k in (1, 31, 61)
    ]
    summary = {
        "trial_id": tid,
        "status": "completed",
        "end_reason": "time_limit",
        "ticks": 240,
        "metrics": {"collisions": 2, "lap_time_s": None},
        "decisions": decisions,
    }
    ended = dt.datetime(2024, 5, 1, 12, 0, 0, tzinfo=dt.UTC)
    live = Live(Settings(database_url=db_url), with_view=False)
    try:
        assert live._record_end(summary, ended) is True
        assert live._record_end(summary, ended) is False
    finally:
        live.shutdown()
    with db.session_scope(db_url) as s:
        t = s.get(Trial, tid)
        assert (t.status, t.end_reason, t.metrics) == (
            "completed",
            "time_limit",
            summary["metrics"],
        )
        assert _utc(t.ended_at) == ended
        events = s.scalars(
            select(Event).where(Event.trial_id == tid, Event.action == "trial.completed")
        ).all()
        assert len(events) == 1 and _utc(events[0].at) == ended
        assert (
            s.scalar(
                select(func.count()).select_from(PsnDecision).where(PsnDecision.trial_id == tid)
            )
            == 3
        )
        assert s.get(Participant, pid).current_step == steps(load_protocol(PROTOCOL)[0]).index(
            "trial:1"
        )


def _chattr(flag: str, *paths: Path) -> bool:
    return all(
        subprocess.run(["chattr", flag, str(p)], capture_output=True).returncode == 0 for p in paths
    )


@pytest.fixture
def sqlite_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[str, Path]]:
    """A migrated SQLite file the app is configured with (trials in the app's process)."""
    path = tmp_path / "held.sqlite"
    url = f"sqlite:///{path}"
    db.upgrade(url)
    probe = tmp_path / "probe"
    probe.write_text("x")
    if not _chattr("+i", probe):
        pytest.skip("making a file unwritable needs chattr +i (root, CAP_LINUX_IMMUTABLE)")
    _chattr("-i", probe)
    monkeypatch.setenv("DATABASE_URL", url)
    monkeypatch.setenv("PSNLAB_PROCESS_PER_PARTICIPANT", "false")
    get_settings.cache_clear()
    yield url, path
    _chattr("-i", path, Path(f"{path}-wal"))
    get_settings.cache_clear()


def test_write_probe_sees_a_read_only_sqlite_file(sqlite_file: tuple[str, Path]) -> None:
    url, path = sqlite_file
    db.check_writable(url)
    files = (path, Path(f"{path}-wal"))
    assert _chattr("+i", *files)
    try:
        with pytest.raises(db.StoreUnavailable):
            db.check_writable(url)
        db.check_connection(url)  # reads still work: only a write shows it
    finally:
        _chattr("-i", *files)
    db.check_writable(url)


def test_trial_end_while_sqlite_cannot_write(sqlite_file: tuple[str, Path]) -> None:
    from server.app import create_app

    url, path = sqlite_file
    pid, code = _participant_at_first_trial(url)
    api = f"/api/p/{code}"
    with TestClient(create_app(with_view=False)) as c:
        live = c.app.state.live
        ends: list[dict[str, Any]] = []
        live.listeners.append(lambda m: ends.append(m) if m["type"] == "trial_end" else None)
        tid = c.post(f"{api}/trial", json={}).json()["trial"]["id"]

        def stored_tick() -> int:
            with db.session_scope(url) as s:
                return s.scalar(select(func.max(Sample.tick)).where(Sample.trial_id == tid)) or 0

        wait_until(lambda: stored_tick() >= 30, 60)  # the fault begins from an observed state
        files = (path, Path(f"{path}-wal"))
        assert _chattr("+i", *files)
        try:
            # the trial ends (4 s) while nothing is written
            end = wait_until(lambda: ends and ends[0], 60)
            assert [h.key for h in live.outbox.held(code)] == [f"trial:{tid}:end"]
            for r in (
                c.get(api),
                c.post(f"{api}/trial", json={}),
                c.post(f"{api}/steps/consent", json={"payload": {"agree": True}}),
            ):
                assert r.status_code == 503 and r.headers["Retry-After"] == "2", r.text
                assert "tries again by itself" in r.json()["detail"]
            h = c.get("/health")
            assert h.status_code == 503 and h.json()["status"] == "degraded"
            assert h.json()["store"].startswith("cannot write: ") and h.json()["held_writes"] == 1
        finally:
            assert _chattr("-i", *files)
        restored = dt.datetime.now(dt.UTC)
        state = wait_until(lambda: (r := c.get(api)).status_code == 200 and r.json(), 60)
        with db.session_scope(url) as s:
            t = s.get(Trial, tid)
            assert (t.status, t.end_reason) == (end["status"], end["end_reason"])
            assert t.metrics == json.loads(json.dumps(end["metrics"]))
            assert _utc(t.ended_at) < restored  # the time it ended, not the time of the write
            assert (
                s.scalar(
                    select(func.count())
                    .select_from(Event)
                    .where(Event.trial_id == tid, Event.action.like("trial.%"))
                )
                == 2
            )  # started, ended
        assert not live.outbox.held() and c.get("/health").json()["status"] == "ok"
        # the next start supersedes nothing: the held end was written first
        seq = 0 if end["status"] == "interrupted" else 1
        assert state["step"] == f"trial:{seq}"
        nxt = c.post(f"{api}/trial", json={})
        assert nxt.status_code == 200 and nxt.json()["trial"]["id"] not in (None, tid)
        with db.session_scope(url) as s:
            assert s.get(Trial, tid).end_reason == end["end_reason"] != "superseded"


def test_write_probe_sees_a_read_only_postgres(pg_server: TempPostgres, pg_url: str) -> None:
    """A read-only PostgreSQL (a standby, default_transaction_read_only): reads work, the
    probe says it cannot write, and its error counts as one to retry, not to drop."""
    name = make_url(pg_url).database
    db.check_writable(pg_url)

    def read_only(on: bool) -> None:
        with psycopg.connect(pg_server.dsn("postgres"), autocommit=True) as conn:
            conn.execute(
                f'ALTER DATABASE "{name}" SET default_transaction_read_only = '
                f"{'on' if on else 'off'}"
            )
        db.engine_for(pg_url).dispose()  # new connections take the setting

    read_only(True)
    try:
        db.check_connection(pg_url)
        with pytest.raises(db.StoreUnavailable, match="read-only"):
            db.check_writable(pg_url)
        with pytest.raises(DBAPIError) as refused, db.session_scope(pg_url) as s:
            s.execute(text("UPDATE alembic_version SET version_num = version_num"))
        assert db.unavailable(refused.value)
    finally:
        read_only(False)
    db.check_writable(pg_url)
