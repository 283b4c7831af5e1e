"""One participant's live parts: the simulation, the viser view and, during a trial, the
TrialRunner. `ParticipantHost` runs them in this process; `RemoteHost` runs a ParticipantHost
in a child process of its own and forwards to it over a pipe, so that each participant's 60 Hz
tick has its own interpreter (its own GIL) and the app's process only routes messages.

Both offer the same small interface to `server.study.live`: `port`, `start_trial(cfg, mode,
params)`, `set_control`, `pause`, `resume`, `stop(reason)`, `alive`, `paused`, `status`,
`trial_id`, `close()`, and call `on_end(summary)` once per trial with its recorded outcome."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from server.study.runner import LiveStatus, RunnerConfig, TrialResult, TrialRunner

log = logging.getLogger(__name__)

EndSummary = dict[str, Any]  # trial_id, status, end_reason, ticks, metrics[, decisions]


class ParticipantHost:
    def __init__(self, task: str, task_kwargs: dict[str, Any], with_view: bool, writer: Any,
                 label: str = "psnlab") -> None:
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
        self.on_end: Callable[[EndSummary], None] = lambda summary: None

    def start_trial(self, cfg: RunnerConfig, mode: str, params: dict[str, Any] | None) -> None:
        """Build the policy (raises if it cannot start) and start the runner."""
        from server.assist.policy import make_policy

        if cfg.time_scale > 1:
            # Faster than real time (bot sessions only) a solve's wall-clock time is k times
            # longer in simulated time than the parking expert is built for, and its plans go
            # stale (blended bots: 0 of 6 parked at k = 4). Solve in the tick instead: the
            # simulated clock then waits for the plan.
            params = {**(params or {}), "nmpc_sync": True}
        policy = make_policy(mode, self.sim.task, params)
        runner = TrialRunner(self.sim, policy, cfg, self.writer, self._ended, self.scene)
        try:
            runner.start()  # warms the policy up first (runner.warm_up): may raise
        except Exception:
            policy.close()
            raise
        self.runner = runner

    def _ended(self, result: TrialResult) -> None:
        """On the runner's thread: flush the samples, compute the metrics, report."""
        from server.study.metrics import trial_metrics

        flushed = self.writer.flush(timeout=5.0)
        try:
            metrics = trial_metrics(self.sim.task, result)
        except Exception:
            log.exception("metrics of trial %s failed", result.trial_id)
            metrics = {}
        metrics.update(late_ticks=result.late_ticks,
                       max_lateness_ms=round(result.max_lateness_ms, 2),
                       samples_flushed=bool(flushed))
        status, reason = result.status, result.end_reason
        if status == "completed" and not flushed:
            status, reason = "interrupted", "storage"
        self.on_end({"trial_id": result.trial_id, "status": status, "end_reason": reason,
                     "ticks": result.ticks, "metrics": metrics, "decisions": result.decisions})

    # -- the live trial ----------------------------------------------------------------------
    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None:
        if self.runner is not None:
            self.runner.set_control(seq, steer, throttle, brake)

    def pause(self) -> None:
        if self.runner is not None:
            self.runner.pause()

    def resume(self) -> None:
        if self.runner is not None:
            self.runner.resume()

    def stop(self, reason: str) -> None:
        if self.runner is not None:
            self.runner.stop(reason)

    @property
    def alive(self) -> bool:
        return self.runner is not None and self.runner.alive

    @property
    def paused(self) -> bool:
        return self.runner is not None and self.runner.paused

    @property
    def status(self) -> LiveStatus:
        return self.runner.status if self.runner is not None else LiveStatus(phase="idle")

    @property
    def trial_id(self) -> int | None:
        return self.runner.cfg.trial_id if self.runner is not None else None

    def join(self, timeout: float | None = None) -> None:
        if self.runner is not None:
            self.runner.join(timeout)

    def close(self) -> None:
        if self.alive:
            self.stop("server_stopped")
            self.join(5.0)
        if self.view is not None:
            self.view.stop()


# -- a ParticipantHost in a child process -----------------------------------------------------


def _child_main(conn: Any, task: str, task_kwargs: dict[str, Any], with_view: bool,
                db_url: str, flush_interval: float, max_held: int, label: str) -> None:
    from server.config import get_settings
    from server.logs import setup_logging
    from server.storage import db
    from server.storage.samples import SampleWriter

    setup_logging(get_settings().log_json)
    writer = SampleWriter(db.make_engine(db_url), flush_interval, max_held)
    send_lock = threading.Lock()

    def send(*msg: Any) -> None:
        with send_lock:
            conn.send(msg)

    try:
        host = ParticipantHost(task, task_kwargs, with_view, writer, label)
    except Exception as exc:
        send("failed", f"{exc.__class__.__name__}: {exc}")
        return
    host.on_end = lambda summary: send("end", summary)
    send("ready", host.port)

    def status_loop() -> None:  # the app's sockets and dashboards read this at 20 Hz
        while True:
            time.sleep(0.05)
            if host.alive:
                st = host.status
                try:
                    send("status", host.trial_id, asdict(st), host.paused)
                except (OSError, ValueError):
                    return

    threading.Thread(target=status_loop, daemon=True, name="status").start()
    try:
        while True:
            msg = conn.recv()
            kind = msg[0]
            if kind == "control":
                host.set_control(*msg[1:])
            elif kind == "start":
                try:
                    host.start_trial(RunnerConfig(**msg[1]), msg[2], msg[3])
                    send("started", None)
                except Exception as exc:
                    log.exception("trial could not start")
                    send("started", f"{exc.__class__.__name__}: {exc}")
            elif kind == "pause":
                host.pause()
            elif kind == "resume":
                host.resume()
            elif kind == "stop":
                host.stop(msg[1])
            elif kind == "close":
                break
    except (EOFError, OSError):
        # The app is gone (a crash or kill -9): stop at once; what is buffered is written.
        host.stop("server_lost")
    host.close()
    writer.close(timeout=5.0)
    os._exit(0)


class RemoteHost:
    """A ParticipantHost in its own process, with the same interface."""

    def __init__(self, task: str, task_kwargs: dict[str, Any], with_view: bool, db_url: str,
                 flush_interval: float, max_held: int, label: str = "psnlab",
                 start_timeout: float = 60.0) -> None:
        ctx = mp.get_context("spawn")  # a clean interpreter: no app threads or sockets forked
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_child_main, name=label, daemon=True,
                                args=(child, task, task_kwargs, with_view, db_url,
                                      flush_interval, max_held, label))
        self.proc.start()
        child.close()
        self._send_lock = threading.Lock()
        self.on_end: Callable[[EndSummary], None] = lambda summary: None
        self._status = LiveStatus(phase="idle")
        self._paused = False
        self._trial_id: int | None = None
        self._alive = False
        self._started = threading.Event()
        self._start_error: str | None = None
        self._ready = threading.Event()
        self._fail: str | None = None
        self.port: int | None = None
        self._receiver = threading.Thread(target=self._receive, daemon=True,
                                          name=f"{label}-recv")
        self._receiver.start()
        if not self._ready.wait(start_timeout) or self._fail:
            self.close()
            raise RuntimeError(f"the participant's process did not start: {self._fail}")

    def _send(self, *msg: Any) -> None:
        with self._send_lock:
            self._conn.send(msg)

    def _receive(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "status":
                if msg[1] == self._trial_id:
                    self._status, self._paused = LiveStatus(**msg[2]), msg[3]
            elif kind == "end":
                self._alive = False
                self._status = LiveStatus(**{**asdict(self._status), "phase": "ended"})
                self.on_end(msg[1])
            elif kind == "started":
                self._start_error = msg[1]
                self._started.set()
            elif kind == "ready":
                self.port = msg[1]
                self._ready.set()
            elif kind == "failed":
                self._fail = msg[1]
                self._ready.set()
        # the child is gone: a trial it was running is over, and nothing more will come
        self._ready.set()
        if self._alive and self._trial_id is not None:
            self._alive = False
            self.on_end({"trial_id": self._trial_id, "status": "interrupted",
                         "end_reason": "worker_lost", "ticks": self._status.tick,
                         "metrics": {}})

    def start_trial(self, cfg: RunnerConfig, mode: str, params: dict[str, Any] | None) -> None:
        self._started.clear()
        self._trial_id, self._alive, self._paused = cfg.trial_id, True, False
        self._status = LiveStatus(phase="countdown", countdown=cfg.countdown_s)
        self._send("start", asdict(cfg), mode, params)
        if not self._started.wait(60.0) or self._start_error:
            self._alive = False
            raise RuntimeError(self._start_error or "the participant's process did not answer")

    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None:
        self._send("control", seq, steer, throttle, brake)

    def pause(self) -> None:
        self._paused = True
        self._send("pause")

    def resume(self) -> None:
        self._paused = False
        self._send("resume")

    def stop(self, reason: str) -> None:
        self._send("stop", reason)

    @property
    def alive(self) -> bool:
        return self._alive

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def status(self) -> LiveStatus:
        return self._status

    @property
    def trial_id(self) -> int | None:
        return self._trial_id

    def join(self, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or 1e9)
        while self._alive and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self) -> None:
        try:
            if self._alive:
                self.stop("server_stopped")
                self.join(5.0)
            self._send("close")
        except (OSError, ValueError):
            pass
        self.proc.join(10.0)
        if self.proc.is_alive():
            self.proc.kill()
