"""The runner's watchdog stops the car and holds it (never reverses), and a hold freezes the
trial's clock: no tick while held, a countdown with the car frozen, then the same state ticks
on; the pause and the countdown are reported as events."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from server.assist.policy import make_policy
from server.sim import Simulation, make_task
from server.study import tick_tuning
from server.study.runner import RunnerConfig, RunnerEvent, TrialResult, TrialRunner, stop_control
from tests.support.waiting import wait_until


class Sink:
    overflowed = False

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, row: tuple) -> None:
        self.rows.append(row)


@pytest.fixture(autouse=True)
def _no_mlockall(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tick_tuning, "lock_memory", lambda: False)  # not in the test process


class Trial:
    """A racing trial under no assistance, with a thread that sends controls while `driving`."""

    def __init__(self, cfg: RunnerConfig) -> None:
        self.sim = Simulation(make_task("racing", time_limit=cfg.time_limit_s))
        self.sink, self.events = Sink(), []
        self.ended = threading.Event()
        self.result: TrialResult | None = None
        self.control = (0.0, 1.0, 0.0)
        self.sending = True
        self.r = TrialRunner(
            self.sim,
            make_policy("none", self.sim.task),
            cfg,
            self.sink,
            self._end,
            on_event=self.events.append,
        )
        self._sender = threading.Thread(target=self._send, daemon=True)

    def _end(self, result: TrialResult) -> None:
        self.result = result
        self.ended.set()

    def _send(self) -> None:
        seq = 0
        while not self.ended.is_set():
            if self.sending:
                self.r.set_control(seq, *self.control)
                seq += 1
            time.sleep(0.004)

    def start(self) -> Trial:
        self.r.start()
        self._sender.start()
        return self

    def finish(self) -> TrialResult:
        assert self.ended.wait(60.0)
        self.r.join(5.0)
        self.sim.close()
        assert self.result is not None
        return self.result


def test_stop_control_brakes_forward_motion_and_never_drives_backwards() -> None:
    assert list(stop_control(0.3, 10.0)) == [0.3, 0.0, 1.0]
    assert list(stop_control(0.3, -2.0)) == [0.3, 1.0, 0.0]  # rolling back: throttle brakes
    assert list(stop_control(0.3, 0.01)) == [0.3, 0.0, 0.0]  # at rest: no pedal, stays put


def test_a_silent_client_is_stopped_and_held_never_reversed() -> None:
    """Full throttle with the wheel turned, then nothing: the watchdog brakes to a standstill
    and holds the car there (before: brake = 1 reversed it at up to 5 m/s)."""
    cfg = RunnerConfig(trial_id=1, time_limit_s=10.0, countdown_s=0.0, time_scale=10.0)
    trial = Trial(cfg)
    trial.control = (0.05, 1.0, 0.0)
    trial.start()
    # 2 s of simulated time at full throttle
    wait_until(lambda: trial.r.status.tick >= 120, 30, interval=0.005)
    trial.sending = False  # the fault starts from the observed state
    silent_from = trial.r.status.tick
    res = trial.finish()
    vx = res.arrays["vx"]
    speed = np.hypot(vx, res.arrays["vy"])
    assert speed[silent_from - 1] > 8.0  # it was moving
    assert vx[silent_from:].min() >= -0.05  # never backwards
    assert speed[-1] < 0.05 and speed[-240:].max() < 0.05  # stopped, and held there
    assert res.arrays["steer"][-1] == pytest.approx(0.05)  # the steering as it was left


def test_a_hold_freezes_the_clock_then_counts_down_from_the_same_state() -> None:
    cfg = RunnerConfig(trial_id=2, time_limit_s=3.0, countdown_s=0.5, holds=("view",))
    trial = Trial(cfg).start()
    time.sleep(0.3)  # held at the start (the view has shown no pose yet): nothing ticks
    assert trial.r.status.phase == "paused" and trial.r.status.tick == 0
    assert trial.r.status.holds == ("view",)
    trial.r.hold("view", False)
    wait_until(lambda: trial.r.status.tick >= 60, 30, interval=0.005)
    trial.r.hold("hidden")  # from an observed state: tick 60 or later stored
    frozen = wait_until(
        lambda: trial.r.status if trial.r.status.phase == "paused" else None, 30, interval=0.005
    )
    time.sleep(0.4)
    assert trial.r.status.tick == frozen.tick and len(trial.sink.rows) == frozen.tick
    trial.r.hold("hidden", False)
    counting = wait_until(
        lambda: trial.r.status if trial.r.status.phase == "countdown" else None, 30, interval=0.005
    )
    assert counting.tick == frozen.tick and (counting.x, counting.y) == (frozen.x, frozen.y)
    assert counting.speed == pytest.approx(frozen.speed)  # frozen, not stopped or reset
    wait_until(lambda: trial.r.status.phase == "driving", 30, interval=0.005)
    res = trial.finish()
    assert res.end_reason == "time_limit"
    ticks = [row[1] for row in trial.sink.rows]
    assert ticks == list(range(1, 181))  # every tick once: the clock stopped while held
    t = np.array([row[2] for row in trial.sink.rows])
    assert np.allclose(np.diff(t), 1 / 60)  # no jump in simulated time
    kinds = [(e.kind, e.tick) for e in trial.events]
    assert kinds == [
        ("paused", 0),
        ("countdown", 0),
        ("resumed", 0),
        ("paused", frozen.tick),
        ("countdown", frozen.tick),
        ("resumed", frozen.tick),
    ]
    resumed: RunnerEvent = trial.events[-1]
    assert resumed.payload["reasons"] == ["hidden"] and resumed.payload["paused_s"] >= 0.4


def test_a_hold_during_the_countdown_waits_again() -> None:
    cfg = RunnerConfig(trial_id=3, time_limit_s=1.0, countdown_s=0.6)
    trial = Trial(cfg).start()
    wait_until(lambda: trial.r.status.phase == "countdown", 30, interval=0.005)
    trial.r.hold("experimenter")
    wait_until(lambda: trial.r.status.phase == "paused", 30, interval=0.005)
    trial.r.hold("experimenter", False)
    res = trial.finish()
    assert res.ticks == 60 and [e.kind for e in trial.events] == ["paused", "countdown", "resumed"]
