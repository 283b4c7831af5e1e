"""PostgreSQL stops in the middle of a trial: the simulation keeps its pace, samples are held and
written after recovery — none lost, none twice; a trial that ends meanwhile has its end held and
written once the database is back, with its real end reason and metrics (never `superseded`);
meanwhile the participant API answers 503 with Retry-After and /health says degraded.

Every fault starts from an observed state (the trial is driving and tick N is stored), never
from a sleep: on a loaded machine the start alone can take seconds."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path

import httpx
import sqlalchemy as sa

from server.testing.harness import LiveServer
from server.testing.tempserver import TempPostgres
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until


def _driving_and_stored(p: Scripted, url: str, tick: int) -> None:
    """Wait until the trial drives and its tick `tick` is stored."""
    eng = sa.create_engine(url)

    def stored() -> int:
        with eng.connect() as c:
            return c.execute(
                sa.text(
                    "select coalesce(max(tick), 0) from samples "
                    "where trial_id = (select max(id) from trials)"
                )
            ).scalar()

    try:
        wait_until(
            lambda: (
                p.last_status.get("phase") == "driving"
                and p.last_status.get("tick", 0) >= tick
                and stored() >= tick
            ),
            120,
        )
    finally:
        eng.dispose()


def test_postgres_outage_mid_trial(tmp_path: Path, artifacts: Path) -> None:
    with TempPostgres() as pg:
        url = pg.create_database("outage")
        server = LiveServer(url, tmp_path / "server.log")
        code = server.create_study("tests/data/long_racing.yaml", 1)[0]
        server.start()
        try:
            p = Scripted(server.base, code)
            p.to_first_trial()
            outage: dict[str, float] = {}

            def outage_thread() -> None:
                _driving_and_stored(p, url, 120)  # 2 s driven and stored
                outage["stopped_at_tick"] = p.last_status["tick"]
                pg.stop_server()
                time.sleep(10.0)  # the outage's length
                outage["restarted_at_tick"] = p.last_status.get("tick", 0)
                pg.start_again()

            t = threading.Thread(target=outage_thread)
            t.start()
            asyncio.run(p.drive(60, until_end=True))
            t.join()
            end = [m for m in p.messages if m["type"] == "trial_end"][0]
            eng = sa.create_engine(url)
            with eng.connect() as c:
                ticks = c.execute(sa.text("select tick from samples order by tick")).scalars().all()
                status, metrics = c.execute(sa.text("select status, metrics from trials")).one()
            eng.dispose()
        finally:
            server.stop()
    held = outage["restarted_at_tick"] - outage["stopped_at_tick"]
    assert held > 400  # ~10 s of ticks went on while the database was away
    assert ticks == list(range(1, 1201))  # all 20 s at 60 Hz, once each
    assert status == "completed" and end["status"] == "completed"
    m = metrics if isinstance(metrics, dict) else json.loads(metrics)
    assert m["samples_flushed"] is True
    (artifacts / "db_outage.json").write_text(
        json.dumps(
            {
                "ticks_during_outage": held,
                "samples_written": len(ticks),
                "late_ticks": m["late_ticks"],
                "max_lateness_ms": m["max_lateness_ms"],
            }
        )
    )


def test_trial_end_during_postgres_outage_is_written_after_recovery(
    tmp_path: Path, artifacts: Path
) -> None:
    with TempPostgres() as pg:
        url = pg.create_database("end_outage")
        server = LiveServer(url, tmp_path / "server.log")
        code = server.create_study("tests/data/outage_racing.yaml", 1)[0]
        server.start()
        api = f"{server.base}/api/p/{code}"
        try:
            p = Scripted(server.base, code)
            p.to_first_trial()
            stopped = threading.Event()

            def outage_thread() -> None:
                _driving_and_stored(p, url, 60)
                pg.stop_server()  # the 4 s trial ends during the outage
                stopped.set()

            t = threading.Thread(target=outage_thread)
            t.start()
            asyncio.run(p.drive(60, until_end=True))
            t.join()
            assert stopped.is_set()
            end = [m for m in p.messages if m["type"] == "trial_end"][0]
            outage_s = time.monotonic()
            # during the outage: 503 with Retry-After, never 500; /health degraded
            answers = [httpx.get(api, timeout=30), httpx.post(f"{api}/trial", json={}, timeout=30)]
            for r in answers:
                assert r.status_code == 503 and r.headers["Retry-After"] == "2", r.text
                assert "tries again by itself" in r.json()["detail"]
            h = httpx.get(f"{server.base}/health", timeout=30)
            assert h.status_code == 503 and h.json()["status"] == "degraded"
            assert h.json()["store"].startswith("cannot write: ")
            assert h.json()["held_writes"] == 1
            pg.start_again()
            state = wait_until(
                lambda: (r := httpx.get(api, timeout=30)).status_code == 200 and r.json(), 120
            )
            recovered_s = time.monotonic() - outage_s
            eng = sa.create_engine(url)
            with eng.connect() as c:
                ((tid, status, reason, metrics),) = c.execute(
                    sa.text("select id, status, end_reason, metrics from trials")
                ).all()
                n_ends = c.execute(
                    sa.text("select count(*) from events where trial_id = :t and action = :a"),
                    {"t": tid, "a": f"trial.{status}"},
                ).scalar()
            assert tid == end["trial_id"] and (status, reason) == (end["status"], end["end_reason"])
            assert metrics == json.loads(json.dumps(end["metrics"])) and n_ends == 1
            h = wait_until(
                lambda: (
                    (r := httpx.get(f"{server.base}/health", timeout=30)).status_code == 200
                    and r.json()
                ),
                120,
            )
            assert h["held_writes"] == 0
            # the next start supersedes nothing: it follows the written end
            assert state["step"] == ("trial:0" if status == "interrupted" else "trial:1")
            nxt = p.start_trial()
            assert nxt["trial"]["running"] and nxt["trial"]["id"] != tid

            def samples() -> list[int] | None:  # the worker writes what it held, in its time
                with eng.connect() as c:
                    ticks = (
                        c.execute(
                            sa.text("select tick from samples where trial_id = :t order by tick"),
                            {"t": tid},
                        )
                        .scalars()
                        .all()
                    )
                return ticks if len(ticks) >= 240 else None

            ticks = wait_until(samples, 30)
            with eng.connect() as c:
                again = c.execute(
                    sa.text("select status, end_reason from trials where id = :t"), {"t": tid}
                ).one()
            eng.dispose()
        finally:
            server.stop()
    assert tuple(again) == (status, reason) and reason != "superseded"
    assert ticks == list(range(1, 241))  # 4 s at 60 Hz, once each (most held, then written)
    (artifacts / "db_outage_trial_end.json").write_text(
        json.dumps(
            {
                "status": status,
                "end_reason": reason,
                "samples_written": len(ticks),
                "recovered_after_s": round(recovered_s, 1),
            }
        )
    )
