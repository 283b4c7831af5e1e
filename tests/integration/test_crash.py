"""kill -9 the server during a trial, start it again: nothing flushed is lost or doubled, the
trial is interrupted and repeated, completed trials are untouched."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import sqlalchemy as sa

from server.testing.harness import LiveServer
from tests.support.scripted import Scripted

PROTOCOL = "tests/data/short_racing.yaml"


def test_kill_9_during_a_trial(tmp_path: Path, artifacts: Path) -> None:
    url = f"sqlite:///{tmp_path / 'crash.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log", {"PSNLAB_LOG_JSON": "true"})
    code = server.create_study(PROTOCOL, 1)[0]
    server.start()
    try:
        p = Scripted(server.base, code)
        p.to_first_trial()
        asyncio.run(p.drive(30, until_end=True))  # trial 1 completes
        assert p.state()["step"] == "trial:1"
        asyncio.run(p.drive(3.5))  # trial 2: 1 s countdown, ~2.5 s of driving, then the kill
        ticks_seen = p.last_status["tick"]
        server.kill()
        eng = sa.create_engine(url)
        with eng.connect() as c:
            t1, t2 = c.execute(sa.text("select id from trials order by id")).scalars().all()
            before = c.execute(
                sa.text("select status, metrics from trials where id=:i"), {"i": t1}
            ).one()

        def count() -> int:
            with eng.connect() as c:
                return c.execute(
                    sa.text("select count(*) from samples where trial_id=:i"), {"i": t2}
                ).scalar()

        # The participant's worker process outlives the app by a moment: it sees the pipe
        # close, stops the trial and writes what it holds. Wait until the count is still.
        flushed, settled_at = count(), time.monotonic()
        while time.monotonic() - settled_at < 2.0:
            time.sleep(0.5)
            if (n := count()) != flushed:
                flushed, settled_at = n, time.monotonic()
        lost = ticks_seen - flushed
        assert ticks_seen > 60 and flushed > 0
        assert lost <= 30 + 12  # at most the 0.5 s flush interval's worth (+ status lag)

        server.start()  # the restart marks the cut trial interrupted
        state = p.state()
        assert state["step"] == "trial:1" and state["trial"]["interrupted_before"]
        with eng.connect() as c:
            rows = c.execute(sa.text("select id, status, end_reason from trials order by id")).all()
            assert [(r.status, r.end_reason) for r in rows] == [
                ("completed", "time_limit"),
                ("interrupted", "server_restart"),
            ]
            ticks = (
                c.execute(
                    sa.text("select tick from samples where trial_id=:i order by tick"), {"i": t2}
                )
                .scalars()
                .all()
            )
            assert ticks == list(range(1, flushed + 1))  # kept, contiguous, none twice
            assert (
                c.execute(
                    sa.text("select status, metrics from trials where id=:i"), {"i": t1}
                ).one()
                == before
            )  # completed trial untouched
        asyncio.run(p.drive(30, until_end=True))  # the trial is run again and completes
        with eng.connect() as c:
            rows = c.execute(sa.text("select seq, attempt, status from trials order by id")).all()
        assert [tuple(r) for r in rows] == [
            (0, 1, "completed"),
            (1, 1, "interrupted"),
            (1, 2, "completed"),
        ]
        assert p.state()["step"] == "questionnaire"
        (artifacts / "crash.json").write_text(
            json.dumps(
                {
                    "ticks_seen_before_kill": ticks_seen,
                    "samples_flushed": flushed,
                    "samples_lost": lost,
                }
            )
        )
    finally:
        server.stop()
