"""PostgreSQL stops for 10 s in the middle of a trial: the simulation keeps its pace, samples
are held and written after recovery — none lost, none twice."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path

import sqlalchemy as sa

from server.bench.harness import LiveServer
from server.storage.tempserver import TempPostgres
from tests.support.scripted import Scripted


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
                time.sleep(4.0)  # 1 s countdown, ~3 s of driving
                outage["stopped_at_tick"] = p.last_status.get("tick", 0)
                pg.stop_server()
                time.sleep(10.0)
                outage["restarted_at_tick"] = p.last_status.get("tick", 0)
                pg.start_again()

            t = threading.Thread(target=outage_thread)
            t.start()
            asyncio.run(p.drive(60, until_end=True))
            t.join()
            end = [m for m in p.messages if m["type"] == "trial_end"][0]
            eng = sa.create_engine(url)
            with eng.connect() as c:
                ticks = c.execute(sa.text("select tick from samples order by tick")
                                  ).scalars().all()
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
    (artifacts / "db_outage.json").write_text(json.dumps(
        {"ticks_during_outage": held, "samples_written": len(ticks),
         "late_ticks": m["late_ticks"], "max_lateness_ms": m["max_lateness_ms"]}))
