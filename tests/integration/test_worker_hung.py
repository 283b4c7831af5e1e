"""A participant's worker stopped (SIGSTOP: a swapped-out or deadlocked process looks the same)
mid-trial, through a real server, while that participant's page keeps sending: the app and the
other participant go on, the stopped worker is found hung (it answers no ping), killed, and its
trial ends `worker_hung`; the participant's next attempt runs in a new worker, to its end.

The fault starts from an observed state (the trial drives and has samples stored)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import httpx
import sqlalchemy as sa

from server.testing.harness import LiveServer
from tests.support.page_client import PageClient
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until
from tests.support.workers import worker_pids

PROTOCOL = "tests/data/short_grace.yaml"  # 6 s trials, countdown 1 s, no assistance


def _stored(eng: sa.Engine, trial_id: int) -> list[int]:
    with eng.connect() as c:
        return list(
            c.execute(
                sa.text("select tick from samples where trial_id=:i order by tick"), {"i": trial_id}
            ).scalars()
        )


def test_a_stopped_worker_is_ended_as_hung_and_nobody_else_waits(
    tmp_path: Path, artifacts: Path
) -> None:
    url = f"sqlite:///{tmp_path / 'h.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    code_a, code_b = server.create_study(PROTOCOL, 2)
    server.start()
    eng = sa.create_engine(url)
    a, b = Scripted(server.base, code_a), Scripted(server.base, code_b)
    try:
        a.to_first_trial()
        wait_until(lambda: len(worker_pids(server)) == 1, 60, "A's worker")
        (victim,) = worker_pids(server)
        b.to_first_trial()
        page_a, page_b = PageClient(server.base, code_a), PageClient(server.base, code_b)
        page_a.heartbeats = page_b.heartbeats = True

        def status(pred: Any) -> Any:
            return lambda m: m["type"] == "status" and pred(m)

        async def scenario() -> dict[str, Any]:
            async with page_a.open(), page_b.open():
                ta = (await asyncio.to_thread(a.start_trial))["trial"]["id"]
                tb = (await asyncio.to_thread(b.start_trial))["trial"]["id"]
                await page_a.wait_for(status(lambda m: m["tick"] >= 90))
                await asyncio.to_thread(wait_until, lambda: _stored(eng, ta), 30, "A's samples")
                os.kill(victim, signal.SIGSTOP)  # A drives and tick N is stored
                stopped_at = time.monotonic()
                n_b = len(page_b.messages)
                async with httpx.AsyncClient(base_url=server.base, timeout=10) as http:
                    for _ in range(5):  # A's page sends on; the app answers everyone
                        assert (await http.get("/health")).status_code == 200
                at, end_a = await page_a.wait_for(lambda m: m["type"] == "trial_end", 60)
                # B's trial ran on meanwhile: its clock moved, and it ends by its limit
                _, moved = await page_b.wait_for(status(lambda m: True), 10, n_b)
                _, end_b = await page_b.wait_for(lambda m: m["type"] == "trial_end", 60)
                return {
                    "ta": ta,
                    "tb": tb,
                    "end_a": end_a,
                    "end_b": end_b,
                    "b_tick_after_stop": moved["tick"],
                    "noticed_s": at - stopped_at,
                }

        out = asyncio.run(scenario())
        end_a, end_b = out["end_a"], out["end_b"]
        assert (end_a["trial_id"], end_a["status"], end_a["end_reason"]) == (
            out["ta"],
            "interrupted",
            "worker_hung",
        )
        assert (end_b["status"], end_b["end_reason"]) == ("completed", "time_limit")
        assert _stored(eng, out["tb"]) == list(range(1, 361))  # B lost no tick
        kept = _stored(eng, out["ta"])
        assert kept and kept == list(range(1, len(kept) + 1))  # A's flushed samples, once
        # the hung worker was killed (a stopped process is ended by SIGKILL too)
        wait_until(lambda: victim not in worker_pids(server), 30, "the hung worker gone")
        with eng.connect() as c:
            row = c.execute(
                sa.text("select status, end_reason from trials where id=:i"), {"i": out["ta"]}
            ).one()
        assert tuple(row) == ("interrupted", "worker_hung")
        (artifacts / "worker_hung.json").write_text(
            json.dumps({"noticed_s": round(out["noticed_s"], 3), "samples_kept": len(kept)})
        )

        # A's next attempt runs in a new worker, to its end
        asyncio.run(a.drive(30, until_end=True))
        with eng.connect() as c:
            rows = c.execute(
                sa.text(
                    "select seq, attempt, status, end_reason from trials "
                    "where participant_id = (select id from participants where code = :c) "
                    "order by id"
                ),
                {"c": code_a},
            ).all()
        assert [tuple(r) for r in rows] == [
            (0, 1, "interrupted", "worker_hung"),
            (0, 2, "completed", "time_limit"),
        ]
    finally:
        for pid in worker_pids(server) if server.proc is not None else []:
            try:
                os.kill(pid, signal.SIGCONT)
            except OSError:
                pass
        server.stop()
