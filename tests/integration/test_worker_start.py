"""Participants' workers started both ways (`PSNLAB_WORKER_START`): forks of a server that
has loaded their libraries once (forkserver, the default) and fresh interpreters. Both run a
trial to its end and are found by name; a forked worker's own memory is well below a spawned
one's, because the libraries it runs and its task's pybullet world are pages it shares."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import sqlalchemy as sa

from server.bench import procs
from server.testing.harness import LiveServer
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until
from tests.support.workers import worker_pids

PROTOCOL = "tests/data/short_grace.yaml"  # 6 s trials, countdown 1 s, no assistance


def _drive_one_trial(tmp_path: Path, start: str) -> tuple[float, str]:
    url = f"sqlite:///{tmp_path / f'{start}.sqlite'}"
    server = LiveServer(
        url, tmp_path / f"{start}.log", {"PSNLAB_WORKER_START": start, "PSNLAB_VIEWS": "false"}
    )
    (code,) = server.create_study(PROTOCOL, 1)
    server.start()
    try:
        p = Scripted(server.base, code)
        p.to_first_trial()
        th = threading.Thread(target=lambda: asyncio.run(p.drive(30, until_end=True)))
        th.start()
        wait_until(lambda: p.last_status.get("phase") == "driving", 30, "driving")
        (pid,) = wait_until(lambda: worker_pids(server) or None, 30, "the worker")
        uss = procs.memory_mb(pid)["uss"]
        th.join(60)
        with sa.create_engine(url).connect() as c:
            status = c.execute(sa.text("select status from trials")).scalar()
        return uss, status
    finally:
        server.stop()


def test_spawned_and_forked_workers_run_trials_and_forks_share_their_libraries(
    tmp_path: Path,
) -> None:
    spawned_uss, spawned = _drive_one_trial(tmp_path, "spawn")
    forked_uss, forked = _drive_one_trial(tmp_path, "forkserver")
    assert spawned == forked == "completed"
    # without the fork server's world a fork's own memory was 0.4 of a spawned one's
    assert forked_uss < 0.3 * spawned_uss, (forked_uss, spawned_uss)
