"""Live participants: each has a host (`server.study.host`) holding its simulation, its viser
view (reached through the app's proxy at /view/{token}/) and, during a trial, its runner — in a
process of its own by default. This module connects a host to the database (the study engine),
to the participant's WebSocket and to the dashboards.

Workers: a participant's host starts when needed (warmed at the instructions, or at Start) and
ends when they no longer need one (their last trial ended, they reached the debrief, were
excluded, withdrawn or deleted) or after `worker_idle_s` without a trial; at most
`max_workers` live at once (idle ones are ended first to make room; else `WorkersBusy`). A
worker that dies is replaced at the next start.

Holds: the running trial is paused while any reason holds (`HOLDS`); the runner counts down
before it ticks again. The page's heartbeat (`page_state`) says whether its tab is visible and
its view shows poses; no heartbeat for `heartbeat_timeout_s` holds the trial too."""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import logging
import queue
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from server.assist.params import AssistParams
from server.config import Settings
from server.storage import db, repo
from server.storage.models import Participant, utcnow
from server.storage.outbox import Outbox
from server.storage.samples import SampleWriter
from server.study import engine, estimators, hosts, plan
from server.study.host import EndSummary, Host, ParticipantHost, RemoteHost
from server.study.refit import Refits, record_failure
from server.study.runner import RunnerConfig, RunnerEvent

log = logging.getLogger(__name__)

Notify = Callable[[dict[str, Any]], None]


END_WAIT_S = 2.0  # a trial's end waits this long for its write before telling the page


class TrialStartError(RuntimeError):
    """A trial could not start (the simulation or the assistance failed)."""


BUSY_RETRY_S = 10  # what a participant turned away at the worker bound is told to wait


class WorkersBusy(TrialStartError):
    """All `max_workers` workers run trials: nothing was started; ask again later."""

    def __init__(self, retry_after: int = BUSY_RETRY_S) -> None:
        super().__init__(f"The study is busy; your place is kept — retrying in {retry_after} s")
        self.retry_after = retry_after


@dataclass(frozen=True)
class LiveRow:
    """A participant's live state on this host, as the dashboard's table shows it."""

    running: bool = False
    paused: bool = False
    paused_by_experimenter: bool = False
    trial_id: int | None = None


# Why a running trial may be held (paused): the experimenter, the control socket closed, the
# tab hidden or unfocused, the page unresponsive (no heartbeat for heartbeat_timeout_s, or its
# thread stalled), the page's view not showing poses, the page silent (its socket open but no
# message of any kind for silence_timeout_s: a client without heartbeats that froze; its trial
# must not run on to be stored as completed without its driver).
HOLDS = ("experimenter", "disconnected", "hidden", "unresponsive", "view", "silent")


@dataclass
class LiveSession:
    participant_id: int
    task: str
    task_kwargs: dict[str, Any]  # make_task's arguments: Protocol.task_kwargs()
    study_id: int | None = None
    view_token: str = field(default_factory=lambda: secrets.token_urlsafe(24))  # hosts.routed_token
    # the key of the page's view cookie (server/api/view_access.py): the view opens to it
    view_key: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    host: Host | None = None
    trial_id: int | None = None
    connection: int = 0  # id of the WebSocket that owns the session (a new tab takes over)
    notify: Notify | None = None  # sends a message to the owning WebSocket
    disconnected_at: float | None = None
    holds: set[str] = field(default_factory=set)  # HOLDS in force (kept between trials)
    heartbeat_at: float | None = None  # the page's last heartbeat (None: it sends none)
    heard_at: float | None = None  # the page's last message of any kind (None: no socket)
    watch_view: bool = False  # the page shows the view: resumes wait until it shows poses
    time_scale: float = 1.0
    grace_s: float = 20.0  # the protocol's reconnect grace for the running trial
    warming: bool = False
    starting: bool = False  # a trial is being started: its host must not be released
    releasing: bool = False
    reserved: bool = False  # counts against max_workers (a host exists or is being made)
    idle_since: float = field(default_factory=time.monotonic)  # no trial running since
    ending: bool = False  # a trial has ended and is being recorded
    # when its trial was cut for nobody being there (monotonic): the worker is released as
    # soon as that end is recorded (idle_since passes it), not after worker_idle_s
    abandoned: float | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    start_lock: threading.Lock = field(default_factory=threading.Lock)
    host_lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def trial_host(self) -> Host | None:
        """The host while it runs a trial (alive, paused, status, set_control, trial_id),
        else None."""
        h = self.host
        return h if h is not None and h.alive and not self.ending else None

    @property
    def running(self) -> bool:
        """A trial of this participant runs on this host."""
        return self.trial_host is not None

    @property
    def paused_by_experimenter(self) -> bool:
        return "experimenter" in self.holds

    @paused_by_experimenter.setter
    def paused_by_experimenter(self, on: bool) -> None:
        (self.holds.add if on else self.holds.discard)("experimenter")


class Live:
    """The registry of live participants, shared by the participant and admin APIs."""

    def __init__(self, settings: Settings, with_view: bool = True) -> None:
        self.settings = settings
        self.url = settings.database_url
        self.with_view = with_view
        self.host_name = settings.app_host_name()  # written on the trials this host runs
        self.processes = settings.process_per_participant
        self.writer = (
            None
            if self.processes
            else SampleWriter(self.url, settings.flush_interval_s, settings.sample_buffer_max)
        )
        self.sessions: dict[int, LiveSession] = {}
        self._by_token: dict[str, LiveSession] = {}
        self.outbox = Outbox()  # trial ends held while the database is away
        self.refits = Refits(self.url, self.broadcast)  # phi_zpd refits during a study
        self._codes: dict[int, str] = {}  # participant id -> code (the owner of held writes)
        self._lock = threading.Lock()
        self.listeners: list[Notify] = [self._watch]  # dashboards, and the worker reviews
        self._events: queue.Queue[tuple[LiveSession, RunnerEvent]] = queue.Queue(10_000)
        self._stop = threading.Event()
        self._loop_thread = threading.Thread(target=self._loop, name="live-loop", daemon=True)
        self._loop_thread.start()
        self._events_thread = threading.Thread(
            target=self._event_loop, name="live-events", daemon=True
        )
        self._events_thread.start()

    # -- lookup ----------------------------------------------------------------------------
    def port_of(self, token: str) -> int | None:
        s = self._by_token.get(token)
        return s.host.port if s and s.host else None

    def view_session(self, token: str) -> LiveSession | None:
        """The participant whose view `token` is (None: no such view on this host)."""
        return self._by_token.get(token)

    def session(
        self, participant: Participant, task: str, task_kwargs: dict[str, Any]
    ) -> LiveSession:
        with self._lock:
            s = self.sessions.get(participant.id)
            if s is None:
                s = LiveSession(
                    participant.id,
                    task,
                    task_kwargs,
                    participant.study_id,
                    view_token=hosts.routed_token(participant.code),
                )
                self.sessions[participant.id] = s
                self._by_token[s.view_token] = s
            return s

    def ensure_view(self, s: LiveSession, make_room: bool = True) -> Host:
        """Start the participant's host: simulation and view (once; again after its worker
        died or was released). Takes seconds: it holds its own lock, never the one the
        WebSocket handlers take. At `max_workers` an idle worker is ended to make room
        (`make_room`), or `WorkersBusy` is raised."""
        with s.host_lock:
            if s.host is not None and s.host.exited:
                self._detach(s, s.host)
            if s.host is not None:
                return s.host
            self._reserve(s, make_room)
            label = f"psnlab-p{s.participant_id}"
            try:
                if self.processes:
                    host: Host = RemoteHost(
                        s.task,
                        s.task_kwargs,
                        self.with_view,
                        self.url,
                        self.settings.flush_interval_s,
                        self.settings.sample_buffer_max,
                        label,
                        start=self.settings.worker_start,
                        log_json=self.settings.log_json,
                    )
                else:
                    host = ParticipantHost(
                        s.task, s.task_kwargs, self.with_view, self.writer, label
                    )
            except BaseException:
                with self._lock:
                    s.reserved = False
                raise
            if self._stop.is_set():  # made while the app shut down: nobody would end it
                with self._lock:
                    s.reserved = False
                host.close()
                raise RuntimeError("the server is shutting down")
            host.on_end = functools.partial(self._on_end, s)
            host.on_event = functools.partial(self._queue_event, s)
            host.on_exit = functools.partial(self._on_exit, s, host)
            s.host, s.idle_since = host, time.monotonic()
            log.info(
                "worker started",
                extra={"fields": {"participant_id": s.participant_id, **self.worker_counts()}},
            )
            return host

    def warm(self, s: LiveSession) -> None:
        """Start the host in the background before the first trial, so that pressing Start
        does not wait for a process, pybullet and viser to come up."""
        if s.host is None and not s.warming:
            s.warming = True
            threading.Thread(
                target=self._warm, args=(s,), daemon=True, name=f"warm-{s.participant_id}"
            ).start()

    def _warm(self, s: LiveSession) -> None:
        try:
            self.ensure_view(s, make_room=False)  # a guess: never at another's expense
        except WorkersBusy:
            pass
        except Exception:
            log.exception("warming participant %s failed", s.participant_id)
        finally:
            s.warming = False

    # -- workers ---------------------------------------------------------------------------
    def worker_counts(self) -> dict[str, int]:
        """Live workers (hosts running or starting) and the bound (0: none)."""
        with self._lock:
            n = sum(1 for s in self.sessions.values() if s.reserved)
        return {"workers": n, "max_workers": self.settings.max_workers}

    def _reserve(self, s: LiveSession, make_room: bool) -> None:
        """Count a worker for `s`, ending the longest-idle one at the bound if allowed."""
        bound = self.settings.max_workers
        with self._lock:
            used = sum(1 for x in self.sessions.values() if x.reserved)
            if bound > 0 and used >= bound:
                victim = self._idle_victim(s) if make_room else None
                if victim is None:
                    log.warning(
                        "worker bound reached",
                        extra={
                            "fields": {"participant_id": s.participant_id, "max_workers": bound}
                        },
                    )
                    raise WorkersBusy()
                threading.Thread(target=victim.close, daemon=True, name="evict").start()
            s.reserved = True

    def _idle_victim(self, s: LiveSession) -> Host | None:
        """Under self._lock: detach and return the longest-idle host (no trial, no start)."""
        idle = sorted(
            (
                x
                for x in self.sessions.values()
                if x is not s
                and x.host is not None
                and x.trial_host is None
                and not (x.starting or x.ending or x.warming)
            ),
            key=lambda x: x.idle_since,
        )
        for x in idle:
            if not x.host_lock.acquire(blocking=False):  # busy: its lock order is the reverse
                continue
            try:
                host, x.host, x.reserved = x.host, None, False
            finally:
                x.host_lock.release()
            log.info(
                "worker ended to make room",
                extra={"fields": {"participant_id": x.participant_id, "for": s.participant_id}},
            )
            return host
        return None

    def _detach(self, s: LiveSession, host: Host) -> None:
        with self._lock:
            if s.host is host:
                s.host, s.reserved = None, False

    def _on_exit(self, s: LiveSession, host: Host) -> None:
        """The worker's process is gone (its running trial has been ended `worker_lost`): the
        next start makes a new one."""
        self._detach(s, host)

    def release(self, s: LiveSession, why: str) -> bool:
        """End the participant's worker unless a trial runs or starts; True if it did."""
        try:
            with s.host_lock:
                host = s.host
                if host is None or host.alive or s.starting or s.ending:
                    return False
                self._detach(s, host)
            host.close()
            log.info(
                "worker released",
                extra={
                    "fields": {
                        "participant_id": s.participant_id,
                        "reason": why,
                        **self.worker_counts(),
                    }
                },
            )
            return True
        finally:
            s.releasing = False

    def _release_soon(self, s: LiveSession, why: str) -> None:
        if not s.releasing:
            s.releasing = True
            threading.Thread(
                target=self.release, args=(s, why), daemon=True, name=f"release-{s.participant_id}"
            ).start()

    def _watch(self, message: dict[str, Any]) -> None:
        """A listener of our own broadcasts: after a trial's end, a step or an intervention,
        see whether the participant still needs a worker."""
        pid = message.get("participant_id")
        s = self.sessions.get(pid) if isinstance(pid, int) else None
        if s is None or message.get("type") not in ("trial_end", "participant", "deleted"):
            return
        if s.host is not None or message["type"] == "deleted":
            threading.Thread(
                target=self._review, args=(s,), daemon=True, name=f"review-{pid}"
            ).start()

    def _review(self, s: LiveSession) -> None:
        try:
            with db.session_scope(self.url) as session:
                why = _leaving(session, session.get(Participant, s.participant_id))
        except Exception as exc:  # the database away: the idle timeout still applies
            log.warning("worker review failed: %s", exc)
            return
        if why is not None:
            self.release(s, why)
        if why == "deleted" and s.host is None:
            with self._lock:
                self.sessions.pop(s.participant_id, None)
                self._by_token.pop(s.view_token, None)

    # -- trial events (pause, countdown, resume) --------------------------------------------
    def _queue_event(self, s: LiveSession, event: RunnerEvent) -> None:
        try:
            self._events.put_nowait((s, event))
        except queue.Full:
            log.error(
                "trial event dropped: the queue is full",
                extra={"fields": {"trial_id": event.trial_id, "kind": event.kind}},
            )
        self.broadcast({"type": "participant", "participant_id": s.participant_id})

    def _event_loop(self) -> None:
        """Writes the runner's events in order; while the database is away they wait (at
        shutdown: one try each)."""
        while True:
            try:
                s, ev = self._events.get(timeout=0.5)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            for attempt in range(60):
                try:
                    with db.session_scope(self.url) as session:
                        repo.log_event(
                            session,
                            "system",
                            f"trial.{ev.kind}",
                            study_id=s.study_id,
                            participant_id=s.participant_id,
                            trial_id=ev.trial_id,
                            payload={"tick": ev.tick, "t": round(ev.t, 4), **ev.payload},
                        )
                    break
                except Exception as exc:
                    if attempt == 59 or self._stop.wait(min(0.25 * 2**attempt, 2.0)):
                        log.error(
                            "trial event not written: %s",
                            exc,
                            extra={"fields": {"trial_id": ev.trial_id, "kind": ev.kind}},
                        )
                        break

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
            s.starting = True  # its host is not released (idle, review, room) meanwhile
            try:
                return self._start_trial(s, participant_id)
            finally:
                s.starting = False

    def _start_trial(self, s: LiveSession, participant_id: int) -> int:
        if s.trial_host is not None:  # already running (double click, second tab)
            assert s.trial_id is not None  # set when that trial started (under start_lock)
            return s.trial_id
        code = self._codes.get(participant_id)
        if s.ending or (code is not None and self.outbox.held(code)):
            # Its running row would be superseded: the page asks again once it is written.
            self.outbox.kick()
            raise db.StoreUnavailable("the last trial is still being saved")
        try:
            self.ensure_view(s)
        except WorkersBusy:
            raise
        except Exception as exc:
            log.exception("the host of participant %s could not start", participant_id)
            raise TrialStartError(f"the simulation could not start ({exc})") from exc
        with db.session_scope(self.url) as session:
            ctx = engine.context(session, session.get_one(Participant, participant_id))
            spec, proto = ctx.trial_spec(), ctx.protocol
            self._codes[participant_id] = ctx.participant.code
        if spec is None:
            raise engine.StepConflict(ctx.step)
        params = getattr(proto.assist, spec.assistance, None) or AssistParams()
        self.refits.wait(participant_id)  # a refit in flight: at most a second
        # The row is committed before the runner starts: its samples always have their trial,
        # and an outage here starts nothing (the request answers 503 and is repeated).
        try:
            with db.session_scope(self.url) as session:
                ctx = engine.context(session, session.get_one(Participant, participant_id))
                hosts.claim(session, participant_id, self.host_name, self.settings.host_lease_s)
                est = estimators.for_trial(session, ctx.study, ctx.participant, spec.assistance)
                trial_id = engine.start_trial(session, ctx, self.host_name, est).id
        except (estimators.EstimatorUnavailable, estimators.EstimatorError) as exc:
            self._start_failed(participant_id, str(exc))
            raise TrialStartError(
                "its assistance's learnability estimator is unavailable (the researcher's "
                "dashboard says why)"
            ) from exc
        params = dataclasses.replace(params, zpd=est.params)
        options = plan.reset_options(spec)
        cfg = RunnerConfig(
            trial_id=trial_id,
            time_limit_s=proto.trial.time_limit_s,
            countdown_s=proto.trial.countdown_s,
            tick_hz=self.settings.tick_hz,
            watchdog_s=self.settings.watchdog_s,
            time_scale=s.time_scale,
            show_goal=proto.show_nudge_target,
            reset_options=options,
            reconnect_grace_s=proto.trial.reconnect_grace_s,
            holds=tuple(sorted(s.holds - {"experimenter"})),
        )
        try:
            host = s.host
            if host is None:  # its worker exited since ensure_view (_on_exit)
                raise RuntimeError("the participant's process has stopped")
            host.start_trial(cfg, spec.assistance, params.to_dict())
        except Exception as exc:
            log.exception("assistance %s could not start", spec.assistance)
            # the attempt is recorded as interrupted (error); the next one starts afresh
            self.outbox.submit(
                f"trial:{trial_id}:end",
                lambda: self._write_end(
                    {
                        "trial_id": trial_id,
                        "status": "interrupted",
                        "end_reason": "error",
                        "ticks": 0,
                        "metrics": {},
                    },
                    [],
                    utcnow(),
                ),
                owner=self._codes[participant_id],
            ).wait(END_WAIT_S)
            raise TrialStartError(f"the assistance could not start ({exc})") from exc
        s.trial_id, s.paused_by_experimenter = trial_id, False
        self._sync_holds(s)  # a heartbeat may have changed them while the trial started
        s.grace_s = proto.trial.reconnect_grace_s
        with s.lock:  # nobody connected (a start by a script, or a page gone): the
            if s.notify is None:  # reconnect grace runs from now, as for a closed socket
                s.disconnected_at = time.monotonic()
            else:  # a connected page's silence counts from the start's answer
                s.heard_at = time.monotonic()
        self.broadcast(
            {
                "type": "trial",
                "participant_id": participant_id,
                "trial_id": trial_id,
                "status": "running",
            }
        )
        return trial_id

    def _start_failed(self, participant_id: int, why: str) -> None:
        """A trial that could not start for a reason the experimenter must fix: the audit
        log and the dashboards say why (the participant's page says only that it failed)."""
        log.error("trial start failed", extra={"fields": {"participant": participant_id}})
        record_failure(self.url, self.broadcast, participant_id, "trial.start_failed", why)

    def _on_end(self, s: LiveSession, summary: EndSummary) -> None:
        """Once per trial, on the host's thread: record the end and tell everyone. The write
        is held and retried while the database is away (`self.outbox`); the participant's
        requests answer 503 until it is written."""
        s.ending = True  # no new trial until this one is recorded (or held)
        trial_id, ended_at = summary["trial_id"], utcnow()
        try:
            held = self.outbox.submit(
                f"trial:{trial_id}:end",
                lambda: self._record_end(summary, ended_at),
                owner=self._codes.get(s.participant_id, str(s.participant_id)),
            )
            written = held.wait(END_WAIT_S)
            if written and not held.dropped and summary["status"] == "completed":
                self.refits.after_end(s.participant_id)
        finally:
            # idle from now, set before `ending` clears: the idle check must never see the
            # trial's whole length as idleness (it released the worker between two trials)
            s.idle_since = time.monotonic()
            s.ending = False
        log.info(
            "trial ended",
            extra={
                "fields": {
                    **{k: summary[k] for k in ("trial_id", "status", "end_reason", "ticks")},
                    "late_ticks": summary["metrics"].get("late_ticks"),
                    "recorded": bool(written and held.result),
                    "held": not written,
                }
            },
        )
        msg = {
            "type": "trial_end",
            **{k: summary[k] for k in ("trial_id", "status", "end_reason", "metrics")},
        }
        if s.notify:
            s.notify(msg)
        self.broadcast({**msg, "participant_id": s.participant_id})

    def _record_end(self, summary: EndSummary, ended_at: dt.datetime) -> bool:
        """The end as the runner reported it, with its PSN decisions; a bad decision row must
        not lose the end (an outage is retried as a whole by the outbox)."""
        decisions = summary.get("decisions") or []
        try:
            return self._write_end(summary, decisions, ended_at)
        except Exception as exc:
            if not decisions or db.unavailable(exc):
                raise
            log.exception("the PSN decisions of trial %s could not be stored", summary["trial_id"])
            return self._write_end(summary, [], ended_at)

    def _write_end(
        self, summary: EndSummary, decisions: list[dict[str, Any]], ended_at: dt.datetime
    ) -> bool:
        """The trial's end and its PSN decisions, in one transaction; repeating it changes
        nothing. The decisions are kept even when the row was ended elsewhere first: they are
        what the policy did, like the samples."""
        tid = summary["trial_id"]
        with db.session_scope(self.url) as session:
            won = engine.finish_trial(
                session,
                tid,
                summary["status"],
                summary["end_reason"],
                summary["metrics"],
                ended_at=ended_at,
            )
            if decisions and not repo.has_psn_decisions(session, tid):
                repo.add_psn_decisions(session, tid, decisions)
        return won

    # -- what the API may ask and tell (its one door to the live layer) ----------------------
    def row_live(self, participant_id: int) -> LiveRow:
        """Whether the participant's trial runs here, is paused, and which it is."""
        s = self.sessions.get(participant_id)
        r = s.trial_host if s is not None else None
        if s is None or r is None:
            return LiveRow(paused_by_experimenter=bool(s and s.paused_by_experimenter))
        return LiveRow(True, bool(r.paused), s.paused_by_experimenter, s.trial_id)

    def status_message(self, s: LiveSession, detail: bool = False) -> dict[str, Any] | None:
        """The running trial's latest status (`LiveStatus.to_message`), None if none runs."""
        r = s.trial_host
        return None if r is None else r.status.to_message(r.trial_id, detail)

    def participant_status(self, participant_id: int) -> dict[str, Any] | None:
        """The live monitor's view of the participant's running trial here (None: none)."""
        s = self.sessions.get(participant_id)
        return None if s is None else self.status_message(s, detail=True)

    def view_url(self, participant_id: int) -> str | None:
        """The participant's own 3D view (viser accepts several clients: staff watch
        alongside), None while they have no worker with a view."""
        s = self.sessions.get(participant_id)
        if s is None or s.host is None or getattr(s.host, "port", None) is None:
            return None
        return f"/view/{s.view_token}/"

    def control(
        self, s: LiveSession, connection: int, seq: int, steer: float, throttle: float, brake: float
    ) -> bool:
        """A control from the socket `connection` to the running trial (dropped when no trial
        runs or another tab took over); never raises. Whether it was passed on."""
        r = s.trial_host
        if r is None or s.connection != connection:
            return False
        r.set_control(seq, steer, throttle, brake)
        return True

    # -- connection and interventions --------------------------------------------------------
    def connect(self, s: LiveSession, notify: Notify, watch_view: bool = False) -> int:
        """A WebSocket takes over the session; the previous one is told and dropped. A trial
        held for the closed socket resumes (after its countdown), once the page's view shows
        poses if it has one (`watch_view`)."""
        with s.lock:
            if s.notify is not None:
                s.notify(
                    {
                        "type": "taken_over",
                        "message": "This study was opened in another tab or window.",
                    }
                )
            s.connection += 1
            s.notify = notify
            s.disconnected_at = None
            s.abandoned = None
            s.heartbeat_at = None  # its heartbeat is watched from its first one
            s.heard_at = time.monotonic()  # its silence from the moment it connects
            s.watch_view = watch_view
            self._set_hold(s, "view", watch_view)  # before "disconnected" clears: no gap
            for reason in ("hidden", "unresponsive", "silent", "disconnected"):
                self._set_hold(s, reason, False)
            return s.connection

    def disconnect(self, s: LiveSession, connection: int) -> None:
        with s.lock:
            if connection != s.connection:
                return  # an old tab that was taken over
            s.notify = None
            s.disconnected_at = time.monotonic()
            s.heartbeat_at = None
            s.heard_at = None
            log.info(
                "participant disconnected",
                extra={
                    "fields": {
                        "participant_id": s.participant_id,
                        "trial_id": s.trial_id,
                        "running": s.trial_host is not None,
                    }
                },
            )
            self._set_hold(s, "disconnected", True)  # freeze the trial while nobody drives

    def heard(self, s: LiveSession, connection: int, now: float) -> None:
        """Any message from the page (a control, a heartbeat, a ping): it is there. A trial held
        for its silence resumes (after its countdown). Cheap: called at the controls' rate."""
        if connection != s.connection:
            return
        s.heard_at = now
        if "silent" in s.holds:
            with s.lock:
                if connection == s.connection:
                    self._set_hold(s, "silent", False)

    def page_state(
        self,
        s: LiveSession,
        connection: int,
        visible: bool,
        view: bool | None,
        responsive: bool = True,
    ) -> None:
        """A heartbeat of the page: its tab is visible and focused (`visible`), its view
        shows poses (`view`, None: it has none), its thread runs (`responsive`)."""
        with s.lock:
            if connection != s.connection:
                return
            s.heartbeat_at = time.monotonic()
            self._set_hold(s, "unresponsive", not responsive)
            self._set_hold(s, "hidden", not visible)
            if s.watch_view and view is not None:
                self._set_hold(s, "view", not view)

    def _set_hold(self, s: LiveSession, reason: str, on: bool) -> None:
        """Under s.lock: record a hold and pass it to the running trial (only changes)."""
        if on == (reason in s.holds):
            return
        (s.holds.add if on else s.holds.discard)(reason)
        if (h := s.trial_host) is not None:
            h.hold(reason, on)

    def _sync_holds(self, s: LiveSession) -> None:
        with s.lock:
            if (h := s.trial_host) is not None:
                for reason in HOLDS:
                    h.hold(reason, reason in s.holds)

    def _loop(self) -> None:
        """Every 0.1 s: a page silent past the heartbeat timeout holds its trial; a socket
        away past the grace interrupts it; an idle worker is released."""
        st = self.settings
        while not self._stop.wait(0.1):
            now = time.monotonic()
            for s in list(self.sessions.values()):
                try:
                    self._check(s, now, st.heartbeat_timeout_s, st.worker_idle_s)
                    self._check_silence(s, now, st.silence_timeout_s)
                except Exception:
                    log.exception("live check of participant %s failed", s.participant_id)

    def _check(self, s: LiveSession, now: float, heartbeat_s: float, idle_s: float) -> None:
        r = s.trial_host
        if (
            s.heartbeat_at is not None
            and now - s.heartbeat_at > heartbeat_s
            and "unresponsive" not in s.holds
        ):
            with s.lock:
                if s.heartbeat_at is not None:
                    log.info(
                        "no heartbeat from the page: trial held",
                        extra={
                            "fields": {
                                "participant_id": s.participant_id,
                                "trial_id": s.trial_id,
                                "silent_s": round(now - s.heartbeat_at, 2),
                            }
                        },
                    )
                    self._set_hold(s, "unresponsive", True)
        if r is not None and s.disconnected_at is not None and now - s.disconnected_at > s.grace_s:
            log.warning(
                "participant away past the grace: trial interrupted",
                extra={
                    "fields": {
                        "participant_id": s.participant_id,
                        "trial_id": s.trial_id,
                        "grace_s": s.grace_s,
                    }
                },
            )
            r.stop("disconnected")
            s.disconnected_at = None
            s.abandoned = now if s.notify is None else None  # nobody there: release it
        if (
            r is None
            and s.host is not None
            and not (s.starting or s.warming or s.ending)
            and (
                (idle_s > 0 and now - s.idle_since > idle_s)
                or (s.abandoned is not None and s.notify is None and s.idle_since >= s.abandoned)
            )
        ):
            self._release_soon(s, "idle" if s.abandoned is None else "abandoned")

    def _check_silence(self, s: LiveSession, now: float, silence_s: float) -> None:
        """A connected page that has sent nothing for `silence_s` holds its running trial."""
        heard = s.heard_at
        if heard is None or now - heard <= silence_s or "silent" in s.holds:
            return
        if s.trial_host is None or s.starting:  # only a running trial, once its start answered
            return
        with s.lock:
            if s.heard_at is None or now - s.heard_at <= silence_s:
                return  # it spoke, or left, meanwhile
            log.info(
                "nothing from the page: trial held",
                extra={
                    "fields": {
                        "participant_id": s.participant_id,
                        "trial_id": s.trial_id,
                        "silent_s": round(now - s.heard_at, 2),
                    }
                },
            )
            self._set_hold(s, "silent", True)

    def _live_trial(self, participant_id: int) -> LiveSession | None:
        s = self.sessions.get(participant_id)
        return s if s is not None and s.trial_host is not None else None

    def pause(self, participant_id: int) -> bool:
        """The experimenter's pause: held until their resume."""
        if (s := self._live_trial(participant_id)) is None:
            return False
        with s.lock:
            self._set_hold(s, "experimenter", True)
        if s.notify:
            s.notify({"type": "paused", "message": "The experimenter paused this trial."})
        return True

    def resume(self, participant_id: int) -> bool:
        if (s := self._live_trial(participant_id)) is None:
            return False
        with s.lock:
            self._set_hold(s, "experimenter", False)
        if s.notify:
            s.notify({"type": "resumed"})
        return True

    def abort(self, participant_id: int, reason: str = "aborted") -> bool:
        if (s := self._live_trial(participant_id)) is None:
            return False
        host = s.trial_host
        if host is None:  # it ended meanwhile
            return False
        host.stop(reason)
        host.join(5.0)
        return True

    def shutdown(self) -> None:
        self._stop.set()
        self.refits.close()
        for s in list(self.sessions.values()):
            if s.host is not None:
                s.host.close()
        self.outbox.close()  # the ends of the trials just stopped, and any held
        self._events_thread.join(5.0)  # their pause events
        if self.writer is not None:
            self.writer.close()


def _leaving(session: Any, p: Participant | None) -> str | None:
    """Why a participant needs no worker any more, or None while they may still drive."""
    if p is None:
        return "deleted"
    if p.excluded or p.status in ("excluded", "withdrawn"):
        return "withdrawn" if p.status == "withdrawn" else "excluded"
    step = engine.context(session, p).step
    if step in ("instructions", "controls") or step.startswith("trial:"):
        return None
    return "debrief" if step == "debrief" else "no_more_trials"
