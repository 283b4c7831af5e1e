"""The trial runner: one simulation ticking at a fixed rate for one participant.

One tick is the heart of the system: read the latest control, let the assistance policy turn it
into the applied control, step the simulation, publish the pose, buffer the sample. Everything
slow (database writes, solver work, metrics) happens off this path: the sample goes to the
SampleWriter's list, the scene update is a few property assignments, and the end of the trial is
handed to a callback on another thread."""

from __future__ import annotations

import ctypes
import gc
import logging
import math
import os
import resource
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from server.sim import vehicle
from server.sim.vehicle import STEER, VX, VY, YAW, YAW_RATE, X, Y
from server.storage.sample_row import SampleRow

log = logging.getLogger(__name__)

LATE_S = 0.005  # a tick that starts more than 5 ms behind schedule is late
# PSN decisions kept per trial: racing replans every 0.5 s, so 30 minutes (the protocol's
# longest trial) make 3600; beyond this they are counted, not kept (bounded memory and pipe).
MAX_DECISIONS = 4000
SWITCH_INTERVAL_S = 0.0005  # the interpreter's thread switch interval while trials run
# A driving trial's status is made every third tick: 20 Hz of simulated time at 60 Hz ticks,
# the rate the app's sockets send it on (server/api/participant.py: STATUS_HZ); at once on the
# first driving tick, when the watchdog trips or clears, and on the trial's last tick.
STATUS_EVERY_TICKS = 3


class Scene(Protocol):
    def update(
        self,
        state: np.ndarray,
        goal: Any = None,
        *,
        seq: int | None = None,
        tick: int | None = None,
        dt: float = 1 / 60,
    ) -> None: ...


class SampleSink(Protocol):
    def add(self, row: SampleRow) -> None: ...

    @property
    def overflowed(self) -> bool: ...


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
    time_limit_s: float = 180.0
    countdown_s: float = 3.0
    tick_hz: float = 60.0
    watchdog_s: float = 0.25
    time_scale: float = 1.0  # > 1 only for bot sessions
    show_goal: bool = False
    reset_options: dict[str, Any] | None = None  # the task's start variant
    reconnect_grace_s: float = 20.0
    holds: tuple[str, ...] = ()  # hold reasons in force at the start (e.g. "view")


@dataclass
class LiveStatus:
    """What the HUD and the live monitor show; replaced (never mutated) each tick."""

    tick: int = 0
    t: float = 0.0
    phase: str = "countdown"  # countdown | driving | paused | ended
    countdown: float = 0.0
    speed: float = 0.0
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    collisions: int = 0
    raw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    applied: tuple[float, float, float] = (0.0, 0.0, 0.0)
    alpha: float = 0.0
    phi_zpd: float | None = None
    goal: tuple[float, float] | None = None
    seq: int = -1
    outcome: dict[str, Any] = field(default_factory=dict)
    watchdog: bool = False
    beam: dict[str, Any] | None = None  # the latest PSN decision (as in TrialResult.decisions)
    holds: tuple[str, ...] = ()  # why the trial is paused (phase "paused")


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


_MCL_ALL_ON_FAULT = 1 | 2 | 4  # MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT (Linux >= 4.4)
_memory_locked: bool | None = None


def lock_memory() -> bool:
    """Keep this process's pages in RAM once touched (mlockall with MCL_ONFAULT: no page is
    faulted in early, so resident memory does not grow). The kernel otherwise pages out library
    code that a tick has not run for a while (here DAMON's `pageout` scheme does so
    continuously), and the next tick that runs it waits for the disk: measured on the parking
    bench, 100 major page faults a minute and ticks up to 66 ms late with an idle machine.
    Only as root or with an unlimited RLIMIT_MEMLOCK: under a finite limit MCL_FUTURE would
    make later allocations fail once the limit is reached. Otherwise it says so once and the
    trial runs as before."""
    global _memory_locked
    if _memory_locked is None:
        _memory_locked = False
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
            log.info("memory not locked (RLIMIT_MEMLOCK is finite): ticks may wait for page faults")
            return False
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(_MCL_ALL_ON_FAULT) == 0:
                _memory_locked = True
            else:
                log.info(
                    "memory not locked (mlockall: %s): ticks may wait for page faults",
                    os.strerror(ctypes.get_errno()),
                )
        except (OSError, AttributeError):
            log.info("memory not locked: no mlockall on this platform")
    return _memory_locked


# SCHED_FIFO priority of the tick thread: above every normal (CFS) thread, below the kernel's
# own real-time threads (priority 50, e.g. interrupt threads) so that they still run first.
TICK_RT_PRIORITY = 10


def realtime_tick_thread() -> bool:
    """Run the calling thread (the tick's) under SCHED_FIFO, where the OS lets it.

    A tick sleeps until its slot; on a busy machine the normal scheduler then leaves the woken
    thread waiting for a CPU behind other processes' time slices: on `psnlab bench assist`
    at load ~7 on 2 cores, 97 ticks of 2,400 were late that way (runnable 20-170 ms before the
    tick ran; tick work under 1 ms) and their backlog made 365 more late
    (server/study/tick_causes.py tells which). A real-time thread runs as soon as it wakes.
    It cannot starve the machine: a tick works a few ms in 16.7, the kernel caps real-time
    threads at 95 % of each second, and SCHED_RESET_ON_FORK keeps it from any child process
    (the NMPC solver stays a normal process at nice 5). Needs root or RLIMIT_RTPRIO;
    PSNLAB_TICK_REALTIME=0 turns it off. False (said once) where it is not possible."""
    global _rt_refused
    if os.environ.get("PSNLAB_TICK_REALTIME", "1") == "0" or not hasattr(os, "SCHED_FIFO"):
        return False
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(TICK_RT_PRIORITY))
        return True
    except OSError as exc:
        if not _rt_refused:
            _rt_refused = True
            log.info("tick thread not real-time (%s): ticks may wait for a CPU", exc)
        return False


def normal_thread() -> None:
    """Back to the normal scheduler (the calling thread), after `realtime_tick_thread`."""
    if hasattr(os, "SCHED_OTHER"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


_rt_refused = False


def warm_up(sim: Any, policy: Any, seed: int | None, options: dict[str, Any] | None) -> Any:
    """Reset the trial after one untimed, unrecorded tick, and return the reset's StepInfo.

    In a fresh process numba loads its cached machine code on a function's first call and torch
    builds its kernels (0.2 to 0.3 s measured), which would otherwise be the first tick the
    participant drives. Then what is alive is frozen out of the garbage collector's reach, so
    that a full collection (about 30 ms with torch, casadi and pybullet loaded) never lands in a
    tick; the caller runs `gc.unfreeze()` when the trial ends."""
    sim.reset(seed=seed, options=options)
    policy.reset(sim)
    sim.step(policy.act(sim, np.zeros(3)).applied)
    info = sim.reset(seed=seed, options=options)
    policy.reset(sim)
    gc.collect()
    gc.freeze()
    return info


class TrialRunner:
    """Ticks `sim` under `policy` in its own thread until the trial ends.

    Holds pause it: while any hold reason is set (the experimenter, a closed socket, a hidden
    tab, a view that is not showing poses yet) no tick runs, so the trial's clock stops. When the
    last one clears, it counts down `countdown_s` with the car frozen, then ticks on from the
    same state: a resume is never a jump in time or speed."""

    def __init__(
        self,
        sim: Any,
        policy: Any,
        cfg: RunnerConfig,
        sink: SampleSink,
        on_end: Callable[[TrialResult], None],
        scene: Scene | None = None,
        on_event: Callable[[RunnerEvent], None] | None = None,
        pull_controls: Callable[[], None] | None = None,
        on_status: Callable[[LiveStatus], None] | None = None,
    ) -> None:
        self.sim, self.policy, self.cfg, self.sink, self.scene = sim, policy, cfg, sink, scene
        # Called on the trial's thread with each new status (a worker's status board).
        self._on_status = on_status or (lambda status: None)
        # Called on the trial's thread before each tick and while it waits: it hands the
        # newest control waiting in a worker's channel to `set_control` (control_channel.py).
        self._pull_controls = pull_controls or (lambda: None)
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
        n = int(cfg.time_limit_s * cfg.tick_hz) + 2
        self._rec = np.zeros((n, 12), dtype=np.float64)  # t, x, y, yaw, vx, vy, steer..brake
        self._n = 0
        self._info: Any = None  # the trial's first StepInfo, from start()
        self._decisions: list[dict[str, Any]] = []
        self._beam: dict[str, Any] | None = None
        self.decisions_dropped = 0

    # -- commands from other threads -------------------------------------------------------
    def start(self) -> None:
        # Hand the GIL back to the tick thread sooner than Python's default 5 ms when another
        # thread (the viser server, the sample writer) holds it: measured on the 3-minute parking
        # bench with the NMPC still in a thread, 7 missed ticks became 1 and the worst lateness
        # 35 -> 12 ms.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        lock_memory()
        # Here, not on the trial's thread: a policy that cannot act fails the start, clearly.
        self._info = warm_up(self.sim, self.policy, self.cfg.trial_id, self.cfg.reset_options)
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
        info = self._info
        end_reason, status = "error", "interrupted"
        realtime_tick_thread()  # this thread only; see there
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

                self._pull_controls()
                raw, tripped = self._raw_control(now, float(info.state[VX]))
                self.watchdog_trips += tripped
                seq = self.control.seq
                decision = self.policy.act(self.sim, raw)
                if tripped:  # nobody is driving: no assistance drives on for them either
                    decision = replace(decision, applied=raw)
                info = self.sim.step(decision.applied)
                self._record(info, raw, decision)
                if self.scene is not None:
                    self.scene.update(
                        info.state,
                        decision.goal if cfg.show_goal else None,
                        seq=seq,
                        tick=info.tick,
                        dt=dt,
                    )
                # The task's own clock or the runner's, whichever ends first, is a time limit.
                timed_out = bool(info.outcome.get("timed_out")) or info.t >= cfg.time_limit_s
                last = self._status
                if (
                    last.phase != "driving"
                    or info.tick - last.tick >= STATUS_EVERY_TICKS
                    or tripped != last.watchdog
                    or timed_out
                    or info.done
                ):
                    self._publish_status(info, decision, raw, "driving", tripped, seq)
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
            normal_thread()  # the end of the trial (metrics, the callback) is not a tick
            gc.unfreeze()  # see warm_up: the trial's objects may be collected again
            close = getattr(self.policy, "close", None)
            if close:
                close()
        self.status = LiveStatus(**{**self.status.__dict__, "phase": "ended"})
        self.on_end(self._result(info, status, end_reason))

    @property
    def status(self) -> LiveStatus:
        return self._status

    @status.setter
    def status(self, value: LiveStatus) -> None:
        self._status = value
        self._on_status(value)

    def _hold_and_count_down(self, info: Any, period: float) -> None:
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
                self._pull_controls()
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

    def _countdown(self, info: Any, period: float) -> bool:
        """True when it ran to its end; False when a hold (or a stop) cut it short."""
        end = time.monotonic() + self.cfg.countdown_s / self.cfg.time_scale
        while (left := end - time.monotonic()) > 0:
            if self._stop_reason or self.holds:
                return False
            self._show(info, "countdown", left * self.cfg.time_scale, ())
            self._pull_controls()
            time.sleep(min(period * 4, left))
        return True

    def _show(self, info: Any, phase: str, countdown: float, holds: tuple[str, ...]) -> None:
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
            beam=self._beam,
            holds=holds,
        )
        if self.scene is not None:
            self.scene.update(s, None, seq=self.control.seq, tick=int(info.tick))

    def _event(self, kind: str, info: Any, **payload: Any) -> None:
        try:
            self.on_event(
                RunnerEvent(self.cfg.trial_id, kind, int(info.tick), float(info.t), payload)
            )
        except Exception:  # a lost event must not stop the trial
            log.exception("trial %s: event %s not delivered", self.cfg.trial_id, kind)

    def _record(self, info: Any, raw: np.ndarray, d: Any) -> None:
        s = info.state
        # the paper's 10-vector as Python floats (tolist: one list, no numpy scalars)
        x, y, z, yaw, pitch, roll, vx, vy, vz, yaw_rate = vehicle.paper_state(s).tolist()
        a = d.applied
        goal = d.goal
        phi = d.phi_zpd
        self.sink.add(
            SampleRow(
                trial_id=self.cfg.trial_id,
                tick=int(info.tick),
                t=float(info.t),
                x=x,
                y=y,
                z=z,
                yaw=yaw,
                pitch=pitch,
                roll=roll,
                vx=vx,
                vy=vy,
                vz=vz,
                yaw_rate=yaw_rate,
                steer_raw=float(raw[0]),
                throttle_raw=float(raw[1]),
                brake_raw=float(raw[2]),
                steer=float(a[0]),
                throttle=float(a[1]),
                brake=float(a[2]),
                alpha=float(d.alpha),
                phi_zpd=None if phi is None else float(phi),
                collision=bool(info.collision),
                candidate=None if d.candidate is None else int(d.candidate),
                goal_x=None if goal is None else float(goal[0]),
                goal_y=None if goal is None else float(goal[1]),
            )
        )
        if self._n < len(self._rec):
            self._rec[self._n] = (
                info.t,
                s[X],
                s[Y],
                s[YAW],
                s[VX],
                s[VY],
                s[YAW_RATE],
                s[STEER],
                a[0],
                a[1],
                a[2],
                float(info.collision),
            )
            self._n += 1
        beam = getattr(d, "beam", None)  # only on the tick of a new PSN beam search
        if beam is not None:
            self._beam = {"tick": int(info.tick), "t": float(info.t), **_json_safe(beam.to_dict())}
            if len(self._decisions) < MAX_DECISIONS:
                self._decisions.append(self._beam)
            else:
                self.decisions_dropped += 1

    def _publish_status(
        self, info: Any, d: Any, raw: np.ndarray, phase: str, tripped: bool, seq: int = -1
    ) -> None:
        s = info.state
        self.status = LiveStatus(
            tick=int(info.tick),
            t=float(info.t),
            phase=phase,
            speed=float(math.hypot(s[VX], s[VY])),
            x=float(s[X]),
            y=float(s[Y]),
            yaw=float(s[YAW]),
            collisions=int(info.collisions),
            raw=_triple(raw),
            applied=_triple(d.applied) if d else (0.0, 0.0, 0.0),
            alpha=float(d.alpha) if d else 0.0,
            phi_zpd=None if d is None or d.phi_zpd is None else float(d.phi_zpd),
            goal=None if d is None or d.goal is None else (float(d.goal[0]), float(d.goal[1])),
            seq=seq,
            outcome=dict(info.outcome),
            watchdog=tripped,
            beam=self._beam,
        )

    def _result(self, info: Any, status: str, end_reason: str) -> TrialResult:
        r = self._rec[: self._n]
        names = (
            "t",
            "x",
            "y",
            "yaw",
            "vx",
            "vy",
            "yaw_rate",
            "steer_state",
            "steer",
            "throttle",
            "brake",
            "collision",
        )
        arrays = {k: r[:, i].copy() for i, k in enumerate(names)}
        if self.decisions_dropped:
            log.warning(
                "trial %s: %d PSN decisions beyond the first %d were not kept",
                self.cfg.trial_id,
                self.decisions_dropped,
                MAX_DECISIONS,
            )
        return TrialResult(
            self.cfg.trial_id,
            status,
            end_reason,
            int(info.tick),
            float(info.t),
            dict(info.outcome),
            arrays,
            self.late_ticks,
            self.max_lateness * 1000.0,
            list(self._decisions),
        )


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    """A (3,) array (steer, throttle, brake) as the status's plain floats."""
    return float(v[0]), float(v[1]), float(v[2])


def _json_safe(v: Any) -> Any:
    """Plain floats and lists, non-finite numbers as None: PostgreSQL's JSON has no NaN."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, bool | int | str) or v is None:
        return v
    f = float(v)
    return f if math.isfinite(f) else None
