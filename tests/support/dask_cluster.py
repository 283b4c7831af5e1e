"""A real local Dask cluster for the tests: a scheduler and two workers started as separate
processes on 127.0.0.1 with Dask's own commands (`dask scheduler`, `dask worker --nthreads 1`),
each in its own process group so that a test can kill a worker (its nanny and process) at once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from tests.support.waiting import wait_until

DASK = Path(sys.executable).parent / "dask"
REPO = Path(__file__).resolve().parents[2]


@dataclass
class LocalCluster:
    address: str
    workers: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as f:  # its own process group: a kill takes the nanny and its worker
        return subprocess.Popen(
            args, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
        )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=20)


@contextmanager
def local_cluster(tmp_path: Path) -> Iterator[LocalCluster]:
    """A scheduler and workers w0 and w1, all registered; stopped on exit."""
    sched_file = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(
            _start(
                [
                    str(DASK),
                    "scheduler",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    "0",
                    "--dashboard-address",
                    "127.0.0.1:0",
                    "--scheduler-file",
                    str(sched_file),
                ],
                tmp_path / "scheduler.log",
            )
        )

        def address() -> str | None:
            try:
                return str(json.loads(sched_file.read_text())["address"])
            except (OSError, ValueError, KeyError):
                return None

        c = LocalCluster(wait_until(address, timeout=60, what="the scheduler's address"))
        for name in ("w0", "w1"):
            w = _start(
                [
                    str(DASK),
                    "worker",
                    "--scheduler-file",
                    str(sched_file),
                    "--nthreads",
                    "1",
                    "--name",
                    name,
                    "--host",
                    "127.0.0.1",
                    "--dashboard-address",
                    "127.0.0.1:0",
                    "--local-directory",
                    str(tmp_path / name),
                ],
                tmp_path / f"{name}.log",
            )
            procs.append(w)
            c.workers[name] = w
        from distributed import Client

        with Client(c.address, set_as_default=False) as client:
            wait_until(
                lambda: len(client.scheduler_info()["workers"]) == 2,
                timeout=90,
                what="two workers registered",
                interval=0.2,
            )
        yield c
    finally:
        for p in reversed(procs):
            _stop(p)
