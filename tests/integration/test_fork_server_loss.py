"""The fork server that participants' workers come from killed (SIGKILL) while a trial runs,
through a real server: that trial completes with every tick stored once (its worker runs on;
only its fork server is gone), and the next participant still gets a worker and completes.

The fault starts from an observed state (the trial drives and has samples stored)."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server.testing.harness import LiveServer
from tests.support.page_client import PageClient
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until
from tests.support.workers import worker_pids

PROTOCOL = "tests/data/short_grace.yaml"  # 6 s trials, countdown 1 s, no assistance


def _ppid(pid: int) -> int:
    with open(f"/proc/{pid}/stat", "rb") as f:
        return int(f.read().rsplit(b")", 1)[1].split()[1])


def _ticks(eng: sa.Engine, trial_id: int) -> list[int]:
    with eng.connect() as c:
        return list(
            c.execute(
                sa.text("select tick from samples where trial_id=:i order by tick"), {"i": trial_id}
            ).scalars()
        )


def test_a_killed_fork_server_ends_no_trial(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'f.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    code_a, code_b = server.create_study(PROTOCOL, 2)
    server.start()
    eng = sa.create_engine(url)
    try:
        a = Scripted(server.base, code_a)
        a.to_first_trial()
        wait_until(lambda: len(worker_pids(server)) == 1, 60, "A's worker")
        (worker,) = worker_pids(server)
        fork_server = _ppid(worker)
        assert server.proc is not None and fork_server != server.proc.pid  # a fork server's
        page = PageClient(server.base, code_a)

        async def scenario() -> tuple[int, dict[str, Any]]:
            async with page.open():
                tid = (await asyncio.to_thread(a.start_trial))["trial"]["id"]
                await page.wait_for(lambda m: m["type"] == "status" and m["tick"] >= 90)
                await asyncio.to_thread(wait_until, lambda: _ticks(eng, tid), 30, "samples")
                os.kill(fork_server, signal.SIGKILL)  # A drives and tick N is stored
                _, end = await page.wait_for(lambda m: m["type"] == "trial_end", 60)
                return tid, end

        tid, end = asyncio.run(scenario())
        assert (end["status"], end["end_reason"]) == ("completed", "time_limit")
        assert _ticks(eng, tid) == list(range(1, 361))
        # the next participant's worker comes from a new fork server, and drives to the end
        b = Scripted(server.base, code_b)
        b.to_first_trial()
        asyncio.run(b.drive(30, until_end=True))
        with eng.connect() as c:
            rows = c.execute(
                sa.text(
                    "select p.code, t.status, t.end_reason from trials t join participants p "
                    "on p.id = t.participant_id order by t.id"
                )
            ).all()
        assert [tuple(r) for r in rows] == [
            (code_a, "completed", "time_limit"),
            (code_b, "completed", "time_limit"),
        ]
    finally:
        server.stop()
