"""Live participants: each has a viser view (its own server on 127.0.0.1, reached through the
app's proxy), a simulation, and while a trial runs a TrialRunner. This module connects the
runner's thread to the database (the study engine) and to the participant's WebSocket."""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from server.config import Settings
from server.storage import db
from server.storage.models import Participant
from server.storage.samples import SampleWriter
from server.study import engine
from server.study.runner import RunnerConfig, TrialResult, TrialRunner

log = logging.getLogger(__name__)

Notify = Callable[[dict[str, Any]], None]


class TrialStartError(RuntimeError):
    """A trial could not start; nothing was recorded."""


@dataclass
class LiveSession:
    participant_id: int
    task: str
    task_options: dict[str, Any]
    view_token: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    host: Any = None  # server.stream.viser_host.ViserHost
    scene: Any = None  # server.stream.scene.ParticipantScene
    sim: Any = None
    runner: TrialRunner | None = None
    trial_id: int | None = None
    connection: int = 0  # id of the WebSocket that owns the session (a new tab takes over)
    notify: Notify | None = None  # sends a message to the owning WebSocket
    disconnected_at: float | None = None
    paused_by_experimenter: bool = False
    time_scale: float = 1.0
    warming: bool = False
    ending: bool = False  # a trial has ended and is being recorded
    lock: threading.Lock = field(default_factory=threading.Lock)
    start_lock: threading.Lock = field(default_factory=threading.Lock)


class Live:
    """The registry of live participants, shared by the participant and admin APIs."""

    def __init__(self, settings: Settings, with_view: bool = True) -> None:
        self.settings = settings
        self.url = settings.database_url
        self.writer = SampleWriter(db.engine_for(self.url), settings.flush_interval_s,
                                   settings.sample_buffer_max)
        self.with_view = with_view
        self.sessions: dict[int, LiveSession] = {}
        self._by_token: dict[str, LiveSession] = {}
        self._lock = threading.Lock()
        self.listeners: list[Notify] = []  # admin dashboards: participant/trial changes
        self._stop = threading.Event()
        self._grace = threading.Thread(target=self._grace_loop, name="live-grace", daemon=True)
        self._grace.start()

    # -- lookup ------------------------------------------------------------------------------
    def port_of(self, token: str) -> int | None:
        s = self._by_token.get(token)
        return s.host.port if s and s.host else None

    def session(self, participant: Participant, task: str, options: dict[str, Any]
                ) -> LiveSession:
        with self._lock:
            s = self.sessions.get(participant.id)
            if s is None:
                s = LiveSession(participant.id, task, options)
                self.sessions[participant.id] = s
                self._by_token[s.view_token] = s
            return s

    def ensure_view(self, s: LiveSession) -> None:
        """Start the participant's simulation and viser view (once)."""
        with s.lock:
            if s.sim is None:
                from server.sim import Simulation, make_task

                s.sim = Simulation(make_task(s.task, **s.task_options))
            if self.with_view and s.host is None:
                from server.stream.scene import ParticipantScene
                from server.stream.viser_host import ViserHost

                s.host = ViserHost(label=f"psnlab-{s.participant_id}")
                s.scene = ParticipantScene(s.host.server, s.sim.task.geometry())
                s.scene.place(s.sim.state)

    def warm(self, s: LiveSession) -> None:
        """Build the simulation and the view in the background before the first trial, so that
        pressing Start does not wait for pybullet and viser to come up."""
        if s.sim is None and not s.warming:
            s.warming = True
            threading.Thread(target=self.ensure_view, args=(s,), daemon=True,
                             name=f"warm-{s.participant_id}").start()

    def broadcast(self, message: dict[str, Any]) -> None:
        for fn in list(self.listeners):
            try:
                fn(message)
            except Exception:  # a closed dashboard must not break a trial
                log.exception("listener failed")

    # -- trials ------------------------------------------------------------------------------
    def start_trial(self, participant_id: int) -> int:
        """Create the next attempt of the participant's current trial and start its runner."""
        s = self.sessions[participant_id]
        with s.start_lock:  # two tabs or a double click start one trial, not two
            return self._start_trial(s, participant_id)

    def _start_trial(self, s: LiveSession, participant_id: int) -> int:
        if s.ending:
            raise TrialStartError("the last trial is still being saved; try again")
        if s.runner is not None and s.runner.alive:
            return s.trial_id  # already running (double click, second tab)
        self.ensure_view(s)
        with db.session_scope(self.url) as session:
            ctx = engine.context(session, session.get(Participant, participant_id))
            spec, proto = ctx.trial_spec(), ctx.protocol
        if spec is None:
            raise engine.StepConflict(ctx.step)
        from server.assist.policy import make_policy

        # Build everything that can fail before the trial's row exists.
        params = getattr(proto.assist, spec.assistance, None)
        try:
            policy = make_policy(spec.assistance, s.task,
                                 params.model_dump() if params is not None else None)
        except Exception as exc:
            log.exception("assistance %s could not start", spec.assistance)
            raise TrialStartError(f"the assistance could not start ({exc.__class__.__name__})"
                                  ) from exc
        with db.session_scope(self.url) as session:
            ctx = engine.context(session, session.get(Participant, participant_id))
            trial_id = engine.start_trial(session, ctx).id
        options = None if spec.start_variant == "default" else {"start": spec.start_variant}
        cfg = RunnerConfig(trial_id=trial_id, time_limit_s=proto.trial.time_limit_s,
                           countdown_s=proto.trial.countdown_s, tick_hz=self.settings.tick_hz,
                           watchdog_s=self.settings.watchdog_s, time_scale=s.time_scale,
                           show_goal=proto.show_nudge_target, reset_options=options,
                           reconnect_grace_s=proto.trial.reconnect_grace_s)
        runner = TrialRunner(s.sim, policy, cfg, self.writer,
                             on_end=lambda r, s=s: self._on_end(s, r), scene=s.scene)
        s.runner, s.trial_id, s.paused_by_experimenter = runner, trial_id, False
        runner.start()
        self.broadcast({"type": "trial", "participant_id": participant_id, "trial_id": trial_id,
                        "status": "running"})
        return trial_id

    def _on_end(self, s: LiveSession, result: TrialResult) -> None:
        """Runs on the runner's thread once the trial has ended."""
        s.ending = True  # no new trial until this one is recorded
        flushed = self.writer.flush(timeout=5.0)
        from server.study.metrics import trial_metrics

        try:
            metrics = trial_metrics(s.sim.task, result)
        except Exception:
            log.exception("metrics of trial %s failed", result.trial_id)
            metrics = {}
        metrics.update(late_ticks=result.late_ticks,
                       max_lateness_ms=round(result.max_lateness_ms, 2),
                       samples_flushed=bool(flushed))
        status = result.status
        if status == "completed" and not flushed:
            status, result.end_reason = "interrupted", "storage"
        try:
            with db.session_scope(self.url) as session:
                won = engine.finish_trial(session, result.trial_id, status, result.end_reason,
                                          metrics)
        except Exception:
            log.exception("recording the end of trial %s failed", result.trial_id)
            won = False
        log.info("trial ended", extra={"fields": {
            "trial_id": result.trial_id, "status": status, "reason": result.end_reason,
            "ticks": result.ticks, "late_ticks": result.late_ticks, "recorded": won}})
        if s.trial_id == result.trial_id:
            s.runner = None  # the trial is over for every reader from here on
        s.ending = False
        msg = {"type": "trial_end", "trial_id": result.trial_id, "status": status,
               "end_reason": result.end_reason, "metrics": metrics}
        if s.notify:
            s.notify(msg)
        self.broadcast({**msg, "participant_id": s.participant_id})

    # -- connection and interventions ----------------------------------------------------------
    def connect(self, s: LiveSession, notify: Notify) -> int:
        """A WebSocket takes over the session; the previous one is told and dropped."""
        with s.lock:
            if s.notify is not None:
                s.notify({"type": "taken_over",
                          "message": "This study was opened in another tab or window."})
            s.connection += 1
            s.notify = notify
            s.disconnected_at = None
            r = s.runner
            if r is not None and r.alive and r.paused and not s.paused_by_experimenter:
                r.resume()  # back after a reload or a dropped network
            return s.connection

    def disconnect(self, s: LiveSession, connection: int) -> None:
        with s.lock:
            if connection != s.connection:
                return  # an old tab that was taken over
            s.notify = None
            s.disconnected_at = time.monotonic()
            if s.runner is not None and s.runner.alive:
                s.runner.pause()  # freeze the trial while nobody drives

    def _grace_loop(self) -> None:
        while not self._stop.wait(0.5):
            for s in list(self.sessions.values()):
                if s.disconnected_at is None or s.runner is None or not s.runner.alive:
                    continue
                grace = s.runner.cfg.reconnect_grace_s
                if time.monotonic() - s.disconnected_at > grace:
                    s.runner.stop("disconnected")
                    s.disconnected_at = None

    def pause(self, participant_id: int, by_experimenter: bool = True) -> bool:
        s = self.sessions.get(participant_id)
        if s is None or s.runner is None or not s.runner.alive:
            return False
        s.paused_by_experimenter = by_experimenter
        s.runner.pause()
        if s.notify:
            s.notify({"type": "paused", "message": "The experimenter paused this trial."})
        return True

    def resume(self, participant_id: int) -> bool:
        s = self.sessions.get(participant_id)
        if s is None or s.runner is None or not s.runner.alive:
            return False
        s.paused_by_experimenter = False
        s.runner.resume()
        if s.notify:
            s.notify({"type": "resumed"})
        return True

    def abort(self, participant_id: int, reason: str = "aborted") -> bool:
        s = self.sessions.get(participant_id)
        if s is None or s.runner is None or not s.runner.alive:
            return False
        s.runner.stop(reason)
        s.runner.join(5.0)
        return True

    def shutdown(self) -> None:
        self._stop.set()
        for s in list(self.sessions.values()):
            if s.runner is not None and s.runner.alive:
                s.runner.stop("server_stopped")
                s.runner.join(5.0)
            if s.host is not None:
                s.host.stop()
        self.writer.close()
