"""One participant's live parts: the simulation, the viser view and, during a trial, the
TrialRunner. `ParticipantHost` runs them in this process; `RemoteHost` runs a ParticipantHost
in a worker process of its own and forwards to it over a pipe, so that each participant's 60 Hz
tick has its own interpreter (its own GIL) and the app's process only routes messages.

Both are a `Host` (the interface `server.study.live` uses). A host calls `on_end(summary)` once
per trial with its recorded outcome, `on_event(event)` when the trial's clock pauses, counts
down or resumes, and (RemoteHost) `on_exit()` once when its process is gone, whatever the cause;
a trial it was running then ends `interrupted` / `worker_lost`. The pipe carries the small
dataclasses below, one class per message."""

from __future__ import annotations

import logging
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, NotRequired, Protocol, TypedDict

import numpy as np

from server.study import heap
from server.study.control_channel import ControlReceiver, control_pair
from server.study.runner import LiveStatus, RunnerConfig, RunnerEvent, TrialResult, TrialRunner
from server.study.status_board import StatusBoard

log = logging.getLogger(__name__)


class EndSummary(TypedDict):
    trial_id: int
    status: str  # completed | interrupted
    end_reason: str
    ticks: int
    metrics: dict[str, Any]
    decisions: NotRequired[list[dict[str, Any]]]  # PSN beam searches (TrialResult.decisions)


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


class ParticipantHost:
    def __init__(
        self,
        task: str,
        task_kwargs: dict[str, Any],
        with_view: bool,
        writer: Any,
        label: str = "psnlab",
        controls: ControlReceiver | None = None,
        on_status: Callable[[int, LiveStatus], None] | None = None,
    ) -> None:
        """`controls`: in a worker, the channel its controls arrive on (read by the trial's
        thread); without one, `set_control` is called directly (threads of the app).
        `on_status(trial_id, status)`: in a worker, each new status, on the trial's thread."""
        from server.sim import Simulation, make_task

        self.sim = Simulation(make_task(task, **task_kwargs))
        self.sim.rollout_open_loop(np.zeros((5, 60, 3)))  # compile the batch kernels now
        self.sim.step(np.zeros(3))
        self.sim.reset()
        self.writer = writer
        self.view = self.scene = None
        self.port: int | None = None
        if with_view:
            from server.stream.scene import ParticipantScene
            from server.stream.viser_host import ViserHost

            self.view = ViserHost(label=label)
            self.scene = ParticipantScene(self.view.server, self.sim.task.geometry())
            self.scene.place(self.sim.state)
            self.port = self.view.port
        self.runner: TrialRunner | None = None
        self._controls = controls
        self._on_status = on_status
        self._running = False
        self._closed = False
        self.on_end: Callable[[EndSummary], None] = lambda summary: None
        self.on_event: Callable[[RunnerEvent], None] = lambda event: None
        self.on_exit: Callable[[], None] = lambda: None

    def start_trial(self, cfg: RunnerConfig, mode: str, params: dict[str, Any] | None) -> None:
        """Build the policy (raises if it cannot start) and start the runner."""
        from server.assist.policy import make_policy

        if self._closed:
            raise RuntimeError("the participant's host is closed")
        if cfg.time_scale > 1:
            # Faster than real time (bot sessions only) a solve's wall-clock time is k times
            # longer in simulated time than the parking expert is built for, and its plans go
            # stale (blended bots: 0 of 6 parked at k = 4). Solve in the tick instead: the
            # simulated clock then waits for the plan.
            params = {**(params or {}), "nmpc_sync": True}
        policy = make_policy(mode, self.sim.task, params)
        if self._controls is not None:
            self._controls.drain()  # what waited since the last trial (newer ones follow)
        on_status = None
        if (publish := self._on_status) is not None:
            trial_id = cfg.trial_id

            def on_status(status: LiveStatus) -> None:
                publish(trial_id, status)

        runner = TrialRunner(
            self.sim,
            policy,
            cfg,
            self.writer,
            self._ended,
            self.scene,
            lambda event: self.on_event(event),
            self.pull_controls if self._controls is not None else None,
            on_status,
        )
        self.runner, self._running = runner, True
        try:
            runner.start()  # warms the policy up first (runner.warm_up): may raise
        except Exception:
            self._running = False
            policy.close()
            raise

    def _ended(self, result: TrialResult) -> None:
        """On the runner's thread: flush the samples, compute the metrics, report."""
        from server.study.metrics import trial_metrics

        flushed = self.writer.flush(timeout=5.0)
        try:
            metrics = trial_metrics(self.sim.task, result)
        except Exception:
            log.exception("metrics of trial %s failed", result.trial_id)
            metrics = {}
        metrics.update(
            late_ticks=result.late_ticks,
            max_lateness_ms=round(result.max_lateness_ms, 2),
            samples_flushed=bool(flushed),
        )
        status, reason = result.status, result.end_reason
        if status == "completed" and not flushed:
            status, reason = "interrupted", "storage"
        self._running = False  # ended: a new trial may start once the end is recorded
        self.on_end(
            {
                "trial_id": result.trial_id,
                "status": status,
                "end_reason": reason,
                "ticks": result.ticks,
                "metrics": metrics,
                "decisions": result.decisions,
            }
        )

    # -- the live trial ----------------------------------------------------------------------
    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None:
        if self.runner is not None:
            self.runner.set_control(seq, steer, throttle, brake)

    def pull_controls(self) -> None:
        """The newest control waiting in the channel, to the runner (none running: dropped)."""
        if self._controls is not None and (control := self._controls.drain()) is not None:
            self.set_control(*control)

    def hold(self, reason: str, on: bool) -> None:
        if self.runner is not None:
            self.runner.hold(reason, on)

    def stop(self, reason: str) -> None:
        if self.runner is not None:
            self.runner.stop(reason)

    @property
    def alive(self) -> bool:
        return self._running

    @property
    def paused(self) -> bool:
        return self.runner is not None and self.runner.paused

    @property
    def status(self) -> LiveStatus:
        return self.runner.status if self.runner is not None else LiveStatus(phase="idle")

    @property
    def trial_id(self) -> int | None:
        return self.runner.cfg.trial_id if self.runner is not None else None

    @property
    def exited(self) -> bool:
        return self._closed

    def join(self, timeout: float | None = None) -> None:
        if self.runner is not None:
            self.runner.join(timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.alive:
            self.stop("server_stopped")
            self.join(5.0)
        if self.view is not None:
            self.view.stop()
        self.sim.close()  # pybullet's world: most of a host's memory


# -- a ParticipantHost in a worker process ----------------------------------------------------


WORKER_NAME = b"psnlab-worker"  # the workers' process name (/proc/PID/comm), for tools


def _name_process(name: bytes) -> None:
    try:  # prctl(PR_SET_NAME): a forked worker is otherwise named like its fork server
        import ctypes

        ctypes.CDLL(None).prctl(15, name, 0, 0, 0)
    except (OSError, AttributeError):
        pass


_contexts: dict[str, Any] = {}


def worker_context(start: str) -> Any:
    """The multiprocessing context workers start in (`Settings.worker_start`). `forkserver`
    (the default): a server process loads `server.study.preload` once and forks each worker
    from it, so the libraries, numba's machine code and the tasks' data are shared pages;
    `spawn`: each worker a fresh interpreter loading everything itself (docs/performance.md,
    "Worker memory")."""
    if start not in _contexts:
        ctx = mp.get_context(start)
        if start == "forkserver":
            ctx.set_forkserver_preload(["server.study.preload"])
        _contexts[start] = ctx
    return _contexts[start]


def _child_main(
    conn: Any,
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
    from server.logs import setup_logging
    from server.storage.samples import SampleWriter

    _name_process(WORKER_NAME)
    setup_logging(log_json)  # the app's setting (a fork server's environment may be older)
    writer = SampleWriter(db_url, flush_interval, max_held)
    send_lock = threading.Lock()

    def send(msg: Any) -> bool:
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
            if isinstance(msg, Hold):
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
        start: str = "forkserver",
        log_json: bool = True,
    ) -> None:
        # Never a fork of the app's process (its threads and sockets): a fork server's child
        # or a fresh interpreter (`worker_context`).
        ctx = worker_context(start)
        self._conn, child = ctx.Pipe()
        self._controls, child_controls = control_pair()
        self._board = StatusBoard.create()  # its file goes once the worker has it open
        self.proc = ctx.Process(
            target=_child_main,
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
        self._send_lock = threading.Lock()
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

    def _send(self, msg: Any) -> bool:
        """Send, or say that the worker is gone (the receiver then reports it): never raises."""
        try:
            with self._send_lock:
                self._conn.send(msg)
            return True
        except (OSError, ValueError, EOFError):
            return False

    def _receive(self) -> None:
        while True:
            try:
                ready = mpc.wait([self._conn, self.proc.sentinel])
                if self._conn not in ready:
                    break  # the process is gone and nothing is left to read
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            if isinstance(msg, Ended):
                self._status = replace(self.status, phase="ended")  # its last, ended
                self._alive = False
                self.on_end(msg.summary)
            elif isinstance(msg, TrialEvent):
                self.on_event(msg.event)
            elif isinstance(msg, Started):
                self._start_error = msg.error
                self._started.set()
            elif isinstance(msg, Ready):
                self.port = msg.port
                self._board.unlink()  # both ends have it mapped
                self._ready.set()
            elif isinstance(msg, Failed):
                self._fail = msg.error
                self._ready.set()
        self._exited = True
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
                    "end_reason": "worker_lost",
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
        self.proc.join(10.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5.0)
        self._controls.close()
        self._board.close()
