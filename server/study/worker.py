"""The participant's worker process: the messages on its pipe (one frozen dataclass a message;
its controls travel beside them on a datagram channel, `server/study/control_channel.py`), the
multiprocessing context it starts in, and its main loop (`worker_main`), which runs a
`ParticipantHost` (`server/study/participant_host.py`) for the app's `RemoteHost`
(`server/study/host.py`) until the app closes it or goes away."""

from __future__ import annotations

import logging
import multiprocessing as mp
import multiprocessing.connection as mpc
import multiprocessing.context as mpx
import os
import socket
import threading
from dataclasses import dataclass
from typing import Any, Literal

from server.study import heap
from server.study.control_channel import ControlReceiver
from server.study.live_status import LiveStatus
from server.study.participant_host import EndSummary, ParticipantHost
from server.study.runner import RunnerConfig, RunnerEvent
from server.study.status_board import StatusBoard

log = logging.getLogger(__name__)


# -- messages on the pipe: app -> worker ----------------------------------------------------


@dataclass(frozen=True)
class StartTrial:
    cfg: RunnerConfig
    mode: str
    params: dict[str, Any] | None


@dataclass(frozen=True)
class Hold:
    reason: str
    on: bool


@dataclass(frozen=True)
class Stop:
    reason: str


@dataclass(frozen=True)
class Close:
    pass


@dataclass(frozen=True)
class Ping:
    """Are you there? Answered at once by the worker's main thread (`Pong`)."""

    n: int


# -- worker -> app ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Ready:
    port: int | None


@dataclass(frozen=True)
class Failed:
    error: str


@dataclass(frozen=True)
class Started:
    error: str | None  # None: the trial runs


@dataclass(frozen=True)
class Ended:
    summary: EndSummary


@dataclass(frozen=True)
class TrialEvent:
    event: RunnerEvent


@dataclass(frozen=True)
class Pong:
    n: int


ToWorker = StartTrial | Hold | Stop | Close | Ping  # what RemoteHost sends, the worker answers
FromWorker = Ready | Failed | Started | Ended | TrialEvent | Pong


# -- the process -------------------------------------------------------------------------------


WORKER_NAME = b"psnlab-worker"  # the workers' process name (/proc/PID/comm), for tools


def _name_process(name: bytes) -> None:
    try:  # prctl(PR_SET_NAME): a forked worker is otherwise named like its fork server
        import ctypes

        ctypes.CDLL(None).prctl(15, name, 0, 0, 0)
    except (OSError, AttributeError):
        pass


WorkerContext = mpx.ForkServerContext | mpx.SpawnContext
_contexts: dict[str, WorkerContext] = {}


def worker_context(start: Literal["forkserver", "spawn"]) -> WorkerContext:
    """The multiprocessing context workers start in (`Settings.worker_start`). `forkserver`
    (the default): a server process loads `server.study.preload` once and forks each worker
    from it, so the libraries, numba's machine code and the tasks' data are shared pages;
    `spawn`: each worker a fresh interpreter loading everything itself (docs/performance.md,
    "Worker memory")."""
    if start not in _contexts:
        if start == "forkserver":
            forkserver = mp.get_context("forkserver")
            forkserver.set_forkserver_preload(["server.study.preload"])
            _contexts[start] = forkserver
        else:
            _contexts[start] = mp.get_context("spawn")
    return _contexts[start]


def worker_main(
    conn: mpc.Connection,
    control_sock: socket.socket,
    task: str,
    task_kwargs: dict[str, Any],
    with_view: bool,
    db_url: str,
    flush_interval: float,
    max_held: int,
    label: str,
    status_path: str,
    log_json: bool = True,
) -> None:
    """The worker's main thread: build the host, say `Ready` (or `Failed`), then carry out
    the app's messages until `Close` or the end of the pipe."""
    from server.logs import setup_logging
    from server.storage.samples import SampleWriter

    _name_process(WORKER_NAME)
    setup_logging(log_json)  # the app's setting (a fork server's environment may be older)
    writer = SampleWriter(db_url, flush_interval, max_held)
    send_lock = threading.Lock()

    def send(msg: FromWorker) -> bool:
        try:
            with send_lock:
                conn.send(msg)
            return True
        except (OSError, ValueError):  # the app is gone: the main loop sees it too
            return False

    board = StatusBoard(status_path)

    def on_status(trial_id: int, status: LiveStatus) -> None:  # the trial's thread
        # each status the runner makes: a driving trial's every third tick (runner.py:
        # STATUS_EVERY_TICKS), the countdown and pause (a few a second), the end
        board.write((trial_id, status))

    try:
        host = ParticipantHost(
            task, task_kwargs, with_view, writer, label, ControlReceiver(control_sock), on_status
        )
    except Exception as exc:
        send(Failed(f"{exc.__class__.__name__}: {exc}"))
        return
    from server.sim.world import release_kept

    release_kept()  # a kept world this worker's task did not take (its resident memory counts it)
    heap.trim()

    def on_end(summary: EndSummary) -> None:
        send(Ended(summary))

    def on_event(event: RunnerEvent) -> None:
        send(TrialEvent(event))

    host.on_end, host.on_event = on_end, on_event
    send(Ready(host.port))
    try:
        while True:
            msg = conn.recv()
            if isinstance(msg, Ping):
                send(Pong(msg.n))
            elif isinstance(msg, Hold):
                host.hold(msg.reason, msg.on)
            elif isinstance(msg, StartTrial):
                try:
                    host.start_trial(msg.cfg, msg.mode, msg.params)
                    send(Started(None))
                except Exception as exc:
                    log.exception("trial could not start")
                    send(Started(f"{exc.__class__.__name__}: {exc}"))
            elif isinstance(msg, Stop):
                host.stop(msg.reason)
            elif isinstance(msg, Close):
                break
    except (EOFError, OSError):
        # The app is gone (a crash or kill -9): stop at once; what is buffered is written.
        host.stop("server_lost")
    host.close()
    writer.close(timeout=5.0)
    os._exit(0)
