"""One participant's live parts: the simulation, the viser view and, during a trial, the
TrialRunner. `ParticipantHost` (`server/study/participant_host.py`) runs them in this process;
`RemoteHost` runs a ParticipantHost in a worker process of its own (`server/study/worker.py`)
and forwards to it over a pipe, so that each participant's 60 Hz tick has its own interpreter
(its own GIL) and the app's process only routes messages.

Both are a `Host` (the interface `server.study.live` uses; it takes `Host`, both hosts and
`EndSummary` from here). A host calls `on_end(summary)` once per trial with its recorded
outcome, `on_event(event)` when the trial's clock pauses, counts down or resumes, and
(RemoteHost) `on_exit()` once when its process is gone, whatever the cause; a trial it was
running then ends `interrupted` / `worker_lost`. The pipe carries the small dataclasses of
`server/study/worker.py`, one class per message.

Nothing the app does waits on a worker: messages to it go through a bounded queue that a
sender thread of its own drains into the pipe, so a worker that stops reading (stopped,
swapped out, deadlocked) blocks that thread only. Its receiver pings it every `PING_EVERY_S`;
a worker that has answered no ping for `HUNG_S` while a trial runs, or whose queue is full,
is hung: it is killed, and its trial ends `interrupted` / `worker_hung`, as for a dead one."""

from __future__ import annotations

import logging
import multiprocessing.connection as mpc
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Literal, Protocol

from server.study.control_channel import control_pair
from server.study.live_status import LiveStatus
from server.study.participant_host import EndSummary, ParticipantHost
from server.study.runner import RunnerConfig, RunnerEvent
from server.study.status_board import StatusBoard
from server.study.worker import (
    Close,
    Ended,
    Failed,
    Hold,
    Ping,
    Pong,
    Ready,
    Started,
    StartTrial,
    Stop,
    ToWorker,
    TrialEvent,
    worker_context,
    worker_main,
)

__all__ = ["EndSummary", "Host", "ParticipantHost", "RemoteHost"]

log = logging.getLogger(__name__)


def _zombie(pid: int) -> bool:
    """A process that has exited and waits for its parent to reap it (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] == b"Z"
    except (OSError, IndexError):
        return False


PING_EVERY_S = 0.25  # how often a worker is asked whether it is there
HUNG_S = 1.5  # no answer for this long while a trial runs: the worker is hung
SEND_QUEUE = 256  # messages waiting for a worker's pipe; more means it stopped reading


class Host(Protocol):
    """What `server.study.live` needs of a participant's host, in process or not."""

    port: int | None  # the viser view's port (None without a view)
    on_end: Callable[[EndSummary], None]
    on_event: Callable[[RunnerEvent], None]
    on_exit: Callable[[], None]

    def start_trial(self, cfg: RunnerConfig, mode: str, params: dict[str, Any] | None) -> None: ...

    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None: ...

    def hold(self, reason: str, on: bool) -> None: ...

    def stop(self, reason: str) -> None: ...

    @property
    def alive(self) -> bool:
        """A trial is running (started and its end not yet reported)."""
        ...

    @property
    def paused(self) -> bool: ...

    @property
    def status(self) -> LiveStatus: ...

    @property
    def trial_id(self) -> int | None: ...

    @property
    def exited(self) -> bool:
        """The host can run nothing more (closed, or its process is gone)."""
        ...

    def join(self, timeout: float | None = None) -> None: ...

    def close(self) -> None: ...


class RemoteHost:
    """A ParticipantHost in its own process, with the same interface. A thread waits on the
    pipe and on the process's sentinel: a worker that dies (kill -9, out of memory) is noticed
    at once, its running trial ends `worker_lost`, and nothing sent to it afterwards raises."""

    def __init__(
        self,
        task: str,
        task_kwargs: dict[str, Any],
        with_view: bool,
        db_url: str,
        flush_interval: float,
        max_held: int,
        label: str = "psnlab",
        start_timeout: float = 60.0,
        start: Literal["forkserver", "spawn"] = "forkserver",
        log_json: bool = True,
    ) -> None:
        # Never a fork of the app's process (its threads and sockets): a fork server's child
        # or a fresh interpreter (`worker_context`).
        ctx = worker_context(start)
        self._conn, child = ctx.Pipe()
        self._controls, child_controls = control_pair()
        self._board = StatusBoard.create()  # its file goes once the worker has it open
        self.proc = ctx.Process(
            target=worker_main,
            name=label,
            daemon=True,
            args=(
                child,
                child_controls,
                task,
                task_kwargs,
                with_view,
                db_url,
                flush_interval,
                max_held,
                label,
                self._board.path,
                log_json,
            ),
        )
        self.proc.start()
        child.close()
        child_controls.close()
        self._outgoing: queue.Queue[ToWorker | None] = queue.Queue(SEND_QUEUE)
        self._hung: str | None = None  # why it was found hung (then killed)
        self._ping_n, self._pinged_at = 0, 0.0
        self._pong_at = time.monotonic()
        self._sender = threading.Thread(target=self._send_loop, daemon=True, name=f"{label}-send")
        self._sender.start()
        self.on_end: Callable[[EndSummary], None] = lambda summary: None
        self.on_event: Callable[[RunnerEvent], None] = lambda event: None
        self.on_exit: Callable[[], None] = lambda: None
        self._status = LiveStatus(phase="idle")
        self._trial_id: int | None = None
        self._alive = False
        self._exited = False
        self._closing = False
        self._started = threading.Event()
        self._start_error: str | None = None
        self._ready = threading.Event()
        self._fail: str | None = None
        self.port: int | None = None
        self._receiver = threading.Thread(target=self._receive, daemon=True, name=f"{label}-recv")
        self._receiver.start()
        if not self._ready.wait(start_timeout) or self._fail or self._exited:
            self.close()
            raise RuntimeError(
                f"the participant's process did not start: {self._fail or 'it exited'}"
            )

    def _send(self, msg: ToWorker) -> bool:
        """Queue a message for the worker, never waiting: False when it is gone, or when it
        has stopped reading (a full queue: it is then ended as hung)."""
        if self._exited:
            return False
        try:
            self._outgoing.put_nowait(msg)
            return True
        except queue.Full:
            self._hang(f"{SEND_QUEUE} messages waiting for its pipe")
            return False

    def _send_loop(self) -> None:
        """The sender thread: the only one that may block on the worker's pipe."""
        while (msg := self._outgoing.get()) is not None:
            try:
                self._conn.send(msg)
            except (OSError, ValueError, EOFError):
                return  # gone: the receiver reports it

    def _watch(self) -> None:
        """On the receiver's thread, between messages: ping the worker; a worker silent for
        HUNG_S while a trial runs (its start answered) is hung."""
        now = time.monotonic()
        if now - self._pinged_at >= PING_EVERY_S:
            self._pinged_at, self._ping_n = now, self._ping_n + 1
            self._send(Ping(self._ping_n))
        running = self._alive and self._started.is_set() and self._ready.is_set()
        if running and now - self._pong_at > HUNG_S and self._hung is None:
            self._hang(f"no answer for {now - self._pong_at:.1f} s")

    def _hang(self, why: str) -> None:
        """End a worker that stopped answering: kill it (SIGKILL ends a stopped process too);
        its sentinel then ends its trial `worker_hung` (`_receive`)."""
        if self._hung is not None or self._exited:
            return
        self._hung = why
        log.warning(
            "participant worker hung: killed",
            extra={"fields": {"pid": self.proc.pid, "trial_id": self._trial_id, "why": why}},
        )
        self._kill()

    def _pid_alive(self) -> bool:
        """The worker's process exists (signal 0), whatever its fork server says."""
        pid = self.proc.pid
        if pid is None:
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return not _zombie(pid)

    def _kill(self) -> None:
        """SIGKILL the worker by its pid: a forkserver child's Popen refuses once its fork
        server has gone (it then takes the child for dead)."""
        if self.proc.pid is not None:
            try:
                os.kill(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def _receive(self) -> None:
        # A forkserver child's sentinel is a pipe from its fork server: when that server dies,
        # the sentinel fires for every child although they run on. Then the pipe alone tells
        # (its end closes when the worker dies), and the trial goes on.
        waits: list[Any] = [self._conn, self.proc.sentinel]
        while True:
            try:
                ready = mpc.wait(waits, PING_EVERY_S / 2)
                if not ready:
                    self._watch()
                    continue
                if self._conn not in ready:
                    if len(waits) == 2 and self._pid_alive():
                        log.warning(
                            "the fork server of a participant worker is gone; it runs on",
                            extra={"fields": {"pid": self.proc.pid, "trial_id": self._trial_id}},
                        )
                        waits = [self._conn]
                        continue
                    break  # the process is gone and nothing is left to read
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            self._watch()
            if isinstance(msg, Pong):
                self._pong_at = time.monotonic()
            elif isinstance(msg, Ended):
                self._status = replace(self.status, phase="ended")  # its last, ended
                self._alive = False
                self.on_end(msg.summary)
            elif isinstance(msg, TrialEvent):
                self.on_event(msg.event)
            elif isinstance(msg, Started):
                self._start_error = msg.error
                self._pong_at = time.monotonic()  # its silence counts from the start's answer
                self._started.set()
            elif isinstance(msg, Ready):
                self.port = msg.port
                self._board.unlink()  # both ends have it mapped
                self._ready.set()
            elif isinstance(msg, Failed):
                self._fail = msg.error
                self._ready.set()
        self._exited = True
        try:
            self._outgoing.put_nowait(None)  # the sender thread ends
        except queue.Full:
            pass  # it is blocked on the dead pipe, which now fails it
        self._ready.set()
        starting = not self._started.is_set()
        self._started.set()  # a start waiting for its answer fails now
        if self._closing:
            return
        log.warning(
            "participant worker exited",
            extra={
                "fields": {
                    "pid": self.proc.pid,
                    "exitcode": self.proc.exitcode,
                    "trial_id": self._trial_id,
                    "running": self._alive,
                }
            },
        )
        if self._alive and self._trial_id is not None and not starting:
            # Its samples are in the database up to its last flush; the rest died with it.
            self._status = replace(self.status, phase="ended")
            self._alive = False
            self.on_end(
                {
                    "trial_id": self._trial_id,
                    "status": "interrupted",
                    "end_reason": "worker_lost" if self._hung is None else "worker_hung",
                    "ticks": self._status.tick,
                    "metrics": {"samples_flushed": False},
                }
            )
        self._alive = False
        self.on_exit()

    def start_trial(self, cfg: RunnerConfig, mode: str, params: dict[str, Any] | None) -> None:
        if self._exited:
            raise RuntimeError("the participant's process has stopped")
        self._started.clear()
        self._start_error = None
        self._trial_id, self._alive = cfg.trial_id, True
        self._status = LiveStatus(
            phase="paused" if cfg.holds else "countdown",
            countdown=cfg.countdown_s,
            holds=tuple(sorted(cfg.holds)),
        )
        sent = self._send(StartTrial(cfg, mode, params))
        if not sent or not self._started.wait(60.0) or self._start_error or self._exited:
            self._alive = False
            raise RuntimeError(self._start_error or "the participant's process did not answer")

    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None:
        self._controls.send(seq, steer, throttle, brake)  # never blocks (control_channel.py)

    def hold(self, reason: str, on: bool) -> None:
        self._send(Hold(reason, on))

    def stop(self, reason: str) -> None:
        self._send(Stop(reason))

    @property
    def alive(self) -> bool:
        return self._alive

    @property
    def paused(self) -> bool:
        return self.status.phase == "paused"

    @property
    def status(self) -> LiveStatus:
        """The trial's newest status from the worker's board while it runs; else the host's
        own (idle, starting, ended)."""
        if self._alive and (got := self._board.read()) is not None and got[0] == self._trial_id:
            return got[1]
        return self._status

    @property
    def trial_id(self) -> int | None:
        return self._trial_id

    @property
    def exited(self) -> bool:
        return self._exited

    def join(self, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or 1e9)
        while self._alive and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self) -> None:
        """End the worker (its trial first, if one runs) and wait for its process."""
        self._closing = True
        if self._alive:
            self.stop("server_stopped")
            self.join(5.0)
        self._send(Close())
        deadline = time.monotonic() + 10.0
        while self._pid_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        if self._pid_alive():
            self._kill()
        self.proc.join(5.0)
        self._controls.close()
        self._board.close()
