"""Live participants: each has a host (`server.study.host`) holding its simulation, its viser
view (reached through the app's proxy at /view/{token}/) and, during a trial, its runner — in a
process of its own by default. This module connects a host to the database (the study engine),
to the participant's WebSocket and to the dashboards."""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.exc import OperationalError

from server.config import Settings
from server.storage import db, repo
from server.storage.models import Participant
from server.storage.samples import SampleWriter
from server.study import engine, plan
from server.study.host import EndSummary, ParticipantHost, RemoteHost
from server.study.runner import RunnerConfig

log = logging.getLogger(__name__)

Notify = Callable[[dict[str, Any]], None]


class TrialStartError(RuntimeError):
    """A trial could not start; nothing was recorded."""


@dataclass
class LiveSession:
    participant_id: int
    task: str
    task_kwargs: dict[str, Any]  # make_task's arguments: Protocol.task_kwargs()
    view_token: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    host: ParticipantHost | RemoteHost | None = None
    trial_id: int | None = None
    connection: int = 0  # id of the WebSocket that owns the session (a new tab takes over)
    notify: Notify | None = None  # sends a message to the owning WebSocket
    disconnected_at: float | None = None
    paused_by_experimenter: bool = False
    time_scale: float = 1.0
    grace_s: float = 20.0  # the protocol's reconnect grace for the running trial
    warming: bool = False
    ending: bool = False  # a trial has ended and is being recorded
    lock: threading.Lock = field(default_factory=threading.Lock)
    start_lock: threading.Lock = field(default_factory=threading.Lock)
    host_lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def runner(self) -> ParticipantHost | RemoteHost | None:
        """The live trial (alive, paused, status, set_control, trial_id), or None."""
        h = self.host
        return h if h is not None and h.alive and not self.ending else None


class Live:
    """The registry of live participants, shared by the participant and admin APIs."""

    def __init__(self, settings: Settings, with_view: bool = True) -> None:
        self.settings = settings
        self.url = settings.database_url
        self.with_view = with_view
        self.processes = settings.process_per_participant
        self.writer = None if self.processes else SampleWriter(
            db.engine_for(self.url), settings.flush_interval_s, settings.sample_buffer_max)
        self.sessions: dict[int, LiveSession] = {}
        self._by_token: dict[str, LiveSession] = {}
        self._lock = threading.Lock()
        self.listeners: list[Notify] = []  # dashboards: participant and trial changes
        self._stop = threading.Event()
        self._grace = threading.Thread(target=self._grace_loop, name="live-grace", daemon=True)
        self._grace.start()

    # -- lookup ----------------------------------------------------------------------------
    def port_of(self, token: str) -> int | None:
        s = self._by_token.get(token)
        return s.host.port if s and s.host else None

    def session(self, participant: Participant, task: str, task_kwargs: dict[str, Any]
                ) -> LiveSession:
        with self._lock:
            s = self.sessions.get(participant.id)
            if s is None:
                s = LiveSession(participant.id, task, task_kwargs)
                self.sessions[participant.id] = s
                self._by_token[s.view_token] = s
            return s

    def ensure_view(self, s: LiveSession) -> None:
        """Start the participant's host: simulation and view (once). Takes seconds: it holds
        its own lock, never the one the WebSocket handlers take."""
        with s.host_lock:
            if s.host is not None:
                return
            label = f"psnlab-p{s.participant_id}"
            if self.processes:
                host: ParticipantHost | RemoteHost = RemoteHost(
                    s.task, s.task_kwargs, self.with_view, self.url,
                    self.settings.flush_interval_s, self.settings.sample_buffer_max, label)
            else:
                host = ParticipantHost(s.task, s.task_kwargs, self.with_view, self.writer,
                                       label)
            host.on_end = lambda summary, s=s: self._on_end(s, summary)
            s.host = host

    def warm(self, s: LiveSession) -> None:
        """Start the host in the background before the first trial, so that pressing Start
        does not wait for a process, pybullet and viser to come up."""
        if s.host is None and not s.warming:
            s.warming = True
            threading.Thread(target=self._warm, args=(s,), daemon=True,
                             name=f"warm-{s.participant_id}").start()

    def _warm(self, s: LiveSession) -> None:
        try:
            self.ensure_view(s)
        except Exception:
            log.exception("warming participant %s failed", s.participant_id)
        finally:
            s.warming = False

    def broadcast(self, message: dict[str, Any]) -> None:
        for fn in list(self.listeners):
            try:
                fn(message)
            except Exception:  # a closed dashboard must not break a trial
                log.exception("listener failed")

    # -- trials ----------------------------------------------------------------------------
    def start_trial(self, participant_id: int) -> int:
        """Create the next attempt of the participant's current trial and start it."""
        s = self.sessions[participant_id]
        with s.start_lock:  # two tabs or a double click start one trial, not two
            return self._start_trial(s, participant_id)

    def _start_trial(self, s: LiveSession, participant_id: int) -> int:
        if s.ending:
            raise TrialStartError("the last trial is still being saved; try again")
        if s.runner is not None:
            return s.trial_id  # already running (double click, second tab)
        try:
            self.ensure_view(s)
        except Exception as exc:
            log.exception("the host of participant %s could not start", participant_id)
            raise TrialStartError(f"the simulation could not start ({exc})") from exc
        with db.session_scope(self.url) as session:
            ctx = engine.context(session, session.get(Participant, participant_id))
            spec, proto = ctx.trial_spec(), ctx.protocol
        if spec is None:
            raise engine.StepConflict(ctx.step)
        params = getattr(proto.assist, spec.assistance, None)
        with db.session_scope(self.url) as session:
            ctx = engine.context(session, session.get(Participant, participant_id))
            trial = engine.start_trial(session, ctx)
            trial_id = trial.id
            options = plan.reset_options(spec)
            cfg = RunnerConfig(trial_id=trial_id, time_limit_s=proto.trial.time_limit_s,
                               countdown_s=proto.trial.countdown_s,
                               tick_hz=self.settings.tick_hz,
                               watchdog_s=self.settings.watchdog_s, time_scale=s.time_scale,
                               show_goal=proto.show_nudge_target, reset_options=options,
                               reconnect_grace_s=proto.trial.reconnect_grace_s)
            try:  # the policy is built here: if it fails, the trial's row is rolled back
                s.host.start_trial(cfg, spec.assistance,
                                   params.model_dump() if params is not None else None)
            except Exception as exc:
                log.exception("assistance %s could not start", spec.assistance)
                raise TrialStartError(f"the assistance could not start ({exc})") from exc
        s.trial_id, s.paused_by_experimenter = trial_id, False
        s.grace_s = proto.trial.reconnect_grace_s
        self.broadcast({"type": "trial", "participant_id": participant_id, "trial_id": trial_id,
                        "status": "running"})
        return trial_id

    def _on_end(self, s: LiveSession, summary: EndSummary) -> None:
        """Once per trial, on the host's thread: record the end and tell everyone."""
        s.ending = True  # no new trial until this one is recorded
        decisions = summary.get("decisions") or []
        try:
            try:
                won = self._record_end(summary, decisions)
            except Exception as exc:
                # A bad decision row must not lose the trial's end; an outage would fail both.
                if not decisions or isinstance(exc, OperationalError):
                    raise
                log.exception("the PSN decisions of trial %s could not be stored",
                              summary["trial_id"])
                won = self._record_end(summary, [])
        except Exception:
            log.exception("recording the end of trial %s failed", summary["trial_id"])
            won = False
        finally:
            s.ending = False
        log.info("trial ended", extra={"fields": {
            **{k: summary[k] for k in ("trial_id", "status", "end_reason", "ticks")},
            "late_ticks": summary["metrics"].get("late_ticks"), "recorded": won}})
        msg = {"type": "trial_end", **{k: summary[k] for k in
                                       ("trial_id", "status", "end_reason", "metrics")}}
        if s.notify:
            s.notify(msg)
        self.broadcast({**msg, "participant_id": s.participant_id})

    def _record_end(self, summary: EndSummary, decisions: list[dict[str, Any]]) -> bool:
        """The trial's end and its PSN decisions, in one transaction. The decisions are kept
        even when the row was ended elsewhere first: they are what the policy did, like the
        samples."""
        with db.session_scope(self.url) as session:
            won = engine.finish_trial(session, summary["trial_id"], summary["status"],
                                      summary["end_reason"], summary["metrics"])
            repo.add_psn_decisions(session, summary["trial_id"], decisions)
        return won

    # -- connection and interventions --------------------------------------------------------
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
            if r is not None and r.paused and not s.paused_by_experimenter:
                r.resume()  # back after a reload or a dropped network
            return s.connection

    def disconnect(self, s: LiveSession, connection: int) -> None:
        with s.lock:
            if connection != s.connection:
                return  # an old tab that was taken over
            s.notify = None
            s.disconnected_at = time.monotonic()
            log.info("participant disconnected", extra={"fields": {
                "participant_id": s.participant_id, "trial_id": s.trial_id,
                "running": s.runner is not None}})
            if s.runner is not None:
                s.runner.pause()  # freeze the trial while nobody drives

    def _grace_loop(self) -> None:
        while not self._stop.wait(0.5):
            for s in list(self.sessions.values()):
                r = s.runner
                if s.disconnected_at is None or r is None:
                    continue
                if time.monotonic() - s.disconnected_at > s.grace_s:
                    log.warning("participant away past the grace: trial interrupted",
                                extra={"fields": {"participant_id": s.participant_id,
                                                  "trial_id": s.trial_id,
                                                  "grace_s": s.grace_s}})
                    r.stop("disconnected")
                    s.disconnected_at = None

    def _live_trial(self, participant_id: int) -> LiveSession | None:
        s = self.sessions.get(participant_id)
        return s if s is not None and s.runner is not None else None

    def pause(self, participant_id: int, by_experimenter: bool = True) -> bool:
        if (s := self._live_trial(participant_id)) is None:
            return False
        s.paused_by_experimenter = by_experimenter
        s.runner.pause()
        if s.notify:
            s.notify({"type": "paused", "message": "The experimenter paused this trial."})
        return True

    def resume(self, participant_id: int) -> bool:
        if (s := self._live_trial(participant_id)) is None:
            return False
        s.paused_by_experimenter = False
        s.runner.resume()
        if s.notify:
            s.notify({"type": "resumed"})
        return True

    def abort(self, participant_id: int, reason: str = "aborted") -> bool:
        if (s := self._live_trial(participant_id)) is None:
            return False
        host = s.runner
        host.stop(reason)
        host.join(5.0)
        return True

    def shutdown(self) -> None:
        self._stop.set()
        for s in list(self.sessions.values()):
            if s.host is not None:
                s.host.close()
        if self.writer is not None:
            self.writer.close()
