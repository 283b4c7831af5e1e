"""The trial runner: one simulation ticking at a fixed rate for one participant.

One tick is the heart of the system: read the latest control, let the assistance policy turn it
into the applied control, step the simulation, publish the pose, buffer the sample. Everything
slow (database writes, solver work, metrics) happens off this path: the sample goes to the
SampleWriter's list, the scene update is a few property assignments, and the end of the trial is
handed to a callback on another thread.

Beside it: what the runner needs of its parts (`tick_protocols.py`), what a trial keeps of its
ticks (`trial_record.py`) and how its process and thread are set up to tick on time
(`tick_tuning.py`)."""

from __future__ import annotations

import gc
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from server.assist.base import Decision
from server.sim import vehicle
from server.sim.simulation import StepInfo
from server.sim.vehicle import VX, VY, YAW, X, Y
from server.study import tick_tuning
from server.study.control_channel import ControlReceiver
from server.study.live_status import LiveStatus
from server.study.tick_protocols import SampleSink, Scene, TickPolicy, TickSim
from server.study.trial_record import TrialRecord

log = logging.getLogger(__name__)

LATE_S = 0.005  # a tick that starts more than 5 ms behind schedule is late
# A driving trial's status is made every third tick: 20 Hz of simulated time at 60 Hz ticks,
# the rate the app's sockets send it on (server/api/participant.py: STATUS_HZ); at once on the
# first driving tick, when the watchdog trips or clears, and on the trial's last tick.
STATUS_EVERY_TICKS = 3


@dataclass
class Control:
    """The participant's latest raw control, as it came over the control WebSocket."""

    seq: int = -1
    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0
    received: float = 0.0  # time.monotonic() of arrival


@dataclass
class TrialResult:
    trial_id: int
    status: str  # completed | interrupted
    end_reason: str  # finished | time_limit | aborted | disconnected | storage | error
    ticks: int
    sim_time_s: float
    outcome: dict[str, Any]
    arrays: dict[str, np.ndarray]  # the trial's samples, for the metrics
    late_ticks: int
    max_lateness_ms: float
    # PSN beam searches: {tick, t, **BeamRecord.to_dict()}, JSON-safe (plain floats, None)
    decisions: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class RunnerConfig:
    trial_id: int
    time_limit_s: float = 180.0  # simulated seconds (`time_limit_ticks` of the simulation)
    countdown_s: float = 3.0
    tick_hz: float = 60.0
    watchdog_s: float = 0.25
    time_scale: float = 1.0  # > 1 only for bot sessions
    show_goal: bool = False
    reset_options: dict[str, Any] | None = None  # the task's start variant
    reconnect_grace_s: float = 20.0
    holds: tuple[str, ...] = ()  # hold reasons in force at the start (e.g. "view")


@dataclass(frozen=True)
class RunnerEvent:
    """A change of the trial's clock that analysts need: `paused` (reasons), `countdown`
    (seconds) and `resumed` (reasons, paused_s), at the tick and simulated time it held."""

    trial_id: int
    kind: str
    tick: int
    t: float
    payload: dict[str, Any] = field(default_factory=dict)


def stop_control(steer: float, vx: float) -> np.ndarray:
    """The watchdog's control: brake to a standstill and hold there, never reverse. Under the
    vehicle's reverse rule brake drives backwards once stopped and throttle brakes while rolling
    backwards, so: brake while moving forward, throttle while moving backward (a bounce), and
    no pedal at rest (the car then stays put)."""
    if vx > vehicle.V_GEAR:
        return np.array([steer, 0.0, 1.0])
    if vx < -vehicle.V_GEAR:
        return np.array([steer, 1.0, 0.0])
    return np.array([steer, 0.0, 0.0])


def time_limit_ticks(time_limit_s: float, dt: float) -> int:
    """The tick on which a trial of `time_limit_s` simulated seconds runs out: the first whose
    time (tick x dt) reaches the limit, at least the first tick. Counted in whole ticks, so
    that the rounding of tick x dt cannot add one (3.7 s at 60 Hz is tick 222, while
    222 * (1 / 60) < 3.7 in floating point)."""
    return max(1, math.ceil(time_limit_s / dt - 1e-6))


class TrialRunner:
    """Ticks `sim` under `policy` in its own thread until the trial ends.

    Controls: `set_control` replaces the latest (threads of the app), or, in a worker, the
    runner drains `controls` (the worker's end of `server/study/control_channel.py`) on its own
    thread before each tick and while it waits; a control that waited since an earlier trial
    is dropped at `start`.

    Holds pause it: while any hold reason is set (the experimenter, a closed socket, a hidden
    tab, a view that is not showing poses yet) no tick runs, so the trial's clock stops. When the
    last one clears, it counts down `countdown_s` with the car frozen, then ticks on from the
    same state: a resume is never a jump in time or speed."""

    def __init__(
        self,
        sim: TickSim,
        policy: TickPolicy,
        cfg: RunnerConfig,
        sink: SampleSink,
        on_end: Callable[[TrialResult], None],
        scene: Scene | None = None,
        on_event: Callable[[RunnerEvent], None] | None = None,
        controls: ControlReceiver | None = None,
        on_status: Callable[[LiveStatus], None] | None = None,
    ) -> None:
        self.sim, self.policy, self.cfg, self.sink, self.scene = sim, policy, cfg, sink, scene
        self._controls = controls
        # Called on the trial's thread with each new status (a worker's status board).
        self._on_status = on_status or (lambda status: None)
        self.on_end = on_end
        self.on_event = on_event or (lambda event: None)
        self.control = Control(received=time.monotonic())
        self.status = LiveStatus(
            phase="paused" if cfg.holds else "countdown",
            countdown=cfg.countdown_s,
            holds=tuple(sorted(cfg.holds)),
        )
        self._holds: set[str] = set(cfg.holds)
        self._holds_lock = threading.Lock()
        self._stop_reason: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"trial-{cfg.trial_id}", daemon=True)
        self.late_ticks = 0
        self.max_lateness = 0.0
        self.watchdog_trips = 0
        # The trial's clock of record is the simulation's tick count (`StepInfo.tick`, the
        # samples' key; `StepInfo.t` is tick x dt): a hold stops it, and wall time never ends
        # a trial, so a bot's trial at time scale k > 1 runs the same ticks in 1/k of the time.
        self._last_tick = time_limit_ticks(cfg.time_limit_s, sim.dt)
        self._record = TrialRecord(cfg.trial_id, sink, self._last_tick)
        self._info: StepInfo | None = None  # the trial's first StepInfo, from start()

    # -- commands from other threads -------------------------------------------------------
    def start(self) -> None:
        if self._controls is not None:
            self._controls.drain()  # what waited since the last trial (newer ones follow)
        sys.setswitchinterval(tick_tuning.SWITCH_INTERVAL_S)  # each of these: see tick_tuning
        tick_tuning.lock_memory()
        # Here, not on the trial's thread: a policy that cannot act fails the start, clearly.
        cfg = self.cfg
        self._info = tick_tuning.warm_up(self.sim, self.policy, cfg.trial_id, cfg.reset_options)
        self._thread.start()

    def set_control(self, seq: int, steer: float, throttle: float, brake: float) -> None:
        """Replace the latest control (values already validated and clamped by the API)."""
        self.control = Control(seq, steer, throttle, brake, time.monotonic())

    def hold(self, reason: str, on: bool = True) -> None:
        """Set (or clear) one reason to hold the trial; it ticks only when none is set."""
        with self._holds_lock:
            if on:
                self._holds.add(reason)
            else:
                self._holds.discard(reason)

    @property
    def holds(self) -> tuple[str, ...]:
        with self._holds_lock:
            return tuple(sorted(self._holds))

    @property
    def paused(self) -> bool:
        return bool(self.holds)

    def stop(self, reason: str) -> None:
        """End the trial early (aborted, disconnected, ...); the trial counts as interrupted."""
        self._stop_reason = self._stop_reason or reason

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # -- the tick loop ----------------------------------------------------------------------
    def _take_controls(self) -> None:
        """The newest control waiting in the channel becomes the latest (the older ones are
        consumed with it); on the trial's thread, so a control wakes no thread of its own."""
        if self._controls is not None and (control := self._controls.drain()) is not None:
            self.set_control(*control)

    def _raw_control(self, now: float, vx: float) -> tuple[np.ndarray, bool]:
        c = self.control
        if now - c.received > self.cfg.watchdog_s:
            # Watchdog: no input for 250 ms -> stop the car (and hold it), steering kept.
            return stop_control(c.steer, vx), True
        return np.array([c.steer, c.throttle, c.brake]), False

    def _run(self) -> None:
        cfg = self.cfg
        period = 1.0 / (cfg.tick_hz * cfg.time_scale)
        dt = 1.0 / cfg.tick_hz
        assert self._info is not None, "start() warms the trial up first"
        info = self._info
        end_reason, status = "error", "interrupted"
        tick_tuning.realtime_tick_thread()  # this thread only
        try:
            self._hold_and_count_down(info, period)
            next_t = time.monotonic()
            while True:
                if self._stop_reason:
                    end_reason = self._stop_reason
                    break
                if self._holds:  # (unlocked: a length read, once a tick)
                    self._hold_and_count_down(info, period)
                    next_t = time.monotonic()
                    continue
                now = time.monotonic()
                if now < next_t:
                    time.sleep(next_t - now)
                    now = time.monotonic()
                lateness = now - next_t
                if lateness > LATE_S:
                    self.late_ticks += 1
                    self.max_lateness = max(self.max_lateness, lateness)
                if lateness > 10 * period:  # far behind (e.g. suspended): do not burst
                    next_t = now
                next_t += period

                self._take_controls()
                raw, tripped = self._raw_control(now, float(info.state[VX]))
                self.watchdog_trips += tripped
                seq = self.control.seq
                decision = self.policy.act(self.sim, raw)
                if tripped:  # nobody is driving: no assistance drives on for them either
                    decision = replace(decision, applied=raw)
                info = self.sim.step(decision.applied)
                self._record.add(info, raw, decision)
                if self.scene is not None:
                    self.scene.update(
                        info.state,
                        decision.goal if cfg.show_goal else None,
                        seq=seq,
                        tick=info.tick,
                        dt=dt,
                    )
                # Out of time: the runner's limit, in ticks, or the task's own (`timed_out`:
                # the same clock, tick x dt, against the task's time_limit; a study gives both
                # the protocol's limit). Before `done`: a task that timed out ends time_limit.
                timed_out = info.tick >= self._last_tick or bool(info.outcome.get("timed_out"))
                last = self._status
                if (
                    last.phase != "driving"
                    or info.tick - last.tick >= STATUS_EVERY_TICKS
                    or tripped != last.watchdog
                    or timed_out
                    or info.done
                ):
                    self._publish_driving(info, decision, raw, tripped, seq)
                if timed_out:
                    end_reason, status = "time_limit", "completed"
                    break
                if info.done:
                    end_reason, status = "finished", "completed"
                    break
                if self.sink.overflowed:
                    end_reason = "storage"
                    break
        except Exception:
            log.exception("trial %s failed", cfg.trial_id)
        finally:
            tick_tuning.normal_thread()  # the trial's end (metrics, callback) is not a tick
            gc.unfreeze()  # see tick_tuning.warm_up: the trial's objects may be collected again
            self.policy.close()
        self.status = replace(self.status, phase="ended")
        self.on_end(self._result(info, status, end_reason))

    @property
    def status(self) -> LiveStatus:
        return self._status

    @status.setter
    def status(self, value: LiveStatus) -> None:
        self._status = value
        self._on_status(value)

    def _hold_and_count_down(self, info: StepInfo, period: float) -> None:
        """Wait while any hold is set, then count down with the car frozen; a hold during the
        countdown waits again. No tick runs here. Returns at once when the trial is stopped."""
        paused_at, reasons = time.monotonic(), set[str]()
        shown = 0.0
        while not self._stop_reason:
            if holds := self.holds:
                if not reasons:
                    self._event("paused", info, reasons=list(holds))
                reasons.update(holds)
                now = time.monotonic()
                if now - shown > 0.2:  # the view keeps receiving the (held) pose: it is live
                    shown = now
                    self._show(info, "paused", 0.0, holds)
                self._take_controls()
                time.sleep(0.02)
                continue
            if reasons:
                self._event("countdown", info, seconds=self.cfg.countdown_s)
            if self._countdown(info, period):
                if reasons:
                    self._event(
                        "resumed",
                        info,
                        reasons=sorted(reasons),
                        paused_s=round(time.monotonic() - paused_at, 3),
                    )
                return

    def _countdown(self, info: StepInfo, period: float) -> bool:
        """True when it ran to its end; False when a hold (or a stop) cut it short. It runs on
        the wall clock, shortened by the time scale like the ticks' period."""
        end = time.monotonic() + self.cfg.countdown_s / self.cfg.time_scale
        while (left := end - time.monotonic()) > 0:
            if self._stop_reason or self.holds:
                return False
            self._show(info, "countdown", left * self.cfg.time_scale, ())
            self._take_controls()
            time.sleep(min(period * 4, left))
        return True

    def _show(self, info: StepInfo, phase: str, countdown: float, holds: tuple[str, ...]) -> None:
        """Status and scene of the frozen car (countdown or paused)."""
        s = info.state
        self.status = LiveStatus(
            tick=int(info.tick),
            t=float(info.t),
            phase=phase,
            countdown=countdown,
            speed=float(math.hypot(s[VX], s[VY])),
            x=float(s[X]),
            y=float(s[Y]),
            yaw=float(s[YAW]),
            collisions=int(info.collisions),
            seq=self.control.seq,
            outcome=dict(info.outcome),
            beam=self._record.beam,
            holds=holds,
        )
        if self.scene is not None:
            self.scene.update(s, None, seq=self.control.seq, tick=int(info.tick))

    def _event(self, kind: str, info: StepInfo, **payload: Any) -> None:
        try:
            self.on_event(
                RunnerEvent(self.cfg.trial_id, kind, int(info.tick), float(info.t), payload)
            )
        except Exception:  # a lost event must not stop the trial
            log.exception("trial %s: event %s not delivered", self.cfg.trial_id, kind)

    def _publish_driving(
        self, info: StepInfo, d: Decision, raw: np.ndarray, tripped: bool, seq: int
    ) -> None:
        s = info.state
        self.status = LiveStatus(
            tick=int(info.tick),
            t=float(info.t),
            phase="driving",
            speed=float(math.hypot(s[VX], s[VY])),
            x=float(s[X]),
            y=float(s[Y]),
            yaw=float(s[YAW]),
            collisions=int(info.collisions),
            raw=_triple(raw),
            applied=_triple(d.applied),
            alpha=float(d.alpha),
            phi_zpd=None if d.phi_zpd is None else float(d.phi_zpd),
            goal=None if d.goal is None else (float(d.goal[0]), float(d.goal[1])),
            seq=seq,
            outcome=dict(info.outcome),
            watchdog=tripped,
            beam=self._record.beam,
        )

    def _result(self, info: StepInfo, status: str, end_reason: str) -> TrialResult:
        return TrialResult(
            self.cfg.trial_id,
            status,
            end_reason,
            int(info.tick),
            float(info.t),
            dict(info.outcome),
            self._record.arrays(),
            self.late_ticks,
            self.max_lateness * 1000.0,
            self._record.kept_decisions(),
        )


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    """A (3,) array (steer, throttle, brake) as the status's plain floats."""
    return float(v[0]), float(v[1]), float(v[2])
