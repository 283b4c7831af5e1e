"""The parking NMPC in a process of its own, beside the simulation's tick.

A solve takes about two ticks. In a thread of the tick's process, IPOPT's callbacks into
casadi's Python layer still take the GIL for milliseconds at a time, and a tick that waits for
it is late (`psnlab bench assist` counts such ticks; figures: docs/performance.md). In its own
process the solver shares nothing with the tick: the tick thread only writes a request to a
socket and, on later ticks, reads the plan when it is there (`poll` never blocks).

The solver process is a plain `python -m` child (a participant's host process is a daemonic
multiprocessing child, which may not start multiprocessing children of its own) talking pickles
over one end of a socket pair. It exits when its parent's end closes, so it cannot outlive a
killed host."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from server.control.parking_nmpc import ParkingNMPC, ParkingScene, Plan

ROOT = Path(__file__).resolve().parents[2]
SOLVER_NICE = 5


class NMPCProcess:
    """`submit` a solve and go on; `latest()` is the newest feasible plan received so far."""

    def __init__(self, scene: ParkingScene, horizon: int, dt: float, params: Any) -> None:
        parent, child = socket.socketpair()
        self._conn = Connection(parent.detach())
        fd = child.fileno()
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(
                [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
            ),
        }
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "server.control.nmpc_process", str(fd)],
            pass_fds=(fd,),
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
        )
        child.close()
        self._conn.send(("build", scene, horizon, dt, params))
        self._plan: Plan | None = None
        self._busy = True  # until the solver has built its problem and said so
        self._epoch = 0  # one per trial: a plan asked for in an earlier trial is dropped
        self.solve_ms: list[float] = []
        self.failed: str | None = None

    def _drain(self) -> None:
        try:
            while self._conn.poll():
                msg = self._conn.recv()
                if msg[0] == "plan":
                    plan: Plan = msg[2]
                    self.solve_ms.append(plan.solve_ms)
                    if plan.ok and msg[1] == self._epoch:
                        self._plan = plan
                elif msg[0] == "error":
                    self.failed = msg[1]
                self._busy = False
        except (EOFError, OSError):  # the solver is gone: the expert keeps its last plan
            self.failed = self.failed or "the NMPC process exited"
            self._busy = True

    def submit(self, x0: np.ndarray, delta0: float, t0: float) -> bool:
        """Ask for a solve from x0 unless one is running (then the request is dropped and the
        tick goes on with the latest plan)."""
        self._drain()
        if self._busy:
            return False
        self._conn.send(("solve", self._epoch, np.array(x0, float), float(delta0), float(t0)))
        self._busy = True
        return True

    def latest(self) -> Plan | None:
        self._drain()
        return self._plan

    def reset(self) -> None:
        """A new trial: forget the plan and the solver's warm start (without waiting for a
        solve in flight: its plan will be dropped)."""
        self._drain()
        self._epoch += 1
        self._plan = None
        if self.failed is None:
            self._conn.send(("reset",))

    def wait_idle(self, timeout: float = 30.0) -> None:
        """For tests and benchmarks: wait until no solve (or build) is running."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self._drain()
            if not self._busy or self.failed:
                return
            self._conn.poll(0.005)

    def close(self) -> None:
        try:
            self._conn.send(("stop",))
        except OSError:
            pass
        self._conn.close()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _serve(conn: Connection) -> None:
    nmpc: ParkingNMPC | None = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        kind = msg[0]
        if kind == "stop":
            return
        try:
            if kind == "build":
                nmpc = ParkingNMPC(msg[1], msg[2], msg[3], msg[4])
                conn.send(("ready",))
            elif kind == "reset" and nmpc is not None:
                nmpc.reset()
            elif kind == "solve" and nmpc is not None:
                conn.send(("plan", msg[1], nmpc.solve(msg[2], msg[3], msg[4])))
        except (EOFError, OSError):
            return
        except Exception as exc:  # report it to the parent, which goes on
            conn.send(("error", f"{type(exc).__name__}: {exc}"[:300]))


if __name__ == "__main__":
    # Background work next to the tick: at equal priority the woken solver preempts the tick
    # thread that just sent it a request (figures: docs/performance.md).
    os.nice(SOLVER_NICE)
    _serve(Connection(int(sys.argv[1])))
