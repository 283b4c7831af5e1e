"""The controls' channel from the app to a worker: the newest control wins, a full channel
drops controls instead of blocking the app, a channel whose worker is gone says so, and a
trial runner reads it on its own thread."""

from __future__ import annotations

import threading

import pytest

from server.assist.policy import make_policy
from server.sim import Simulation, make_task
from server.study import tick_tuning
from server.study.control_channel import ControlReceiver, control_pair
from server.study.runner import RunnerConfig, TrialRunner


def test_newest_control_wins_and_a_drained_channel_is_empty() -> None:
    sender, sock = control_pair()
    receiver = ControlReceiver(sock)
    assert receiver.drain() is None
    for seq in range(5):
        assert sender.send(seq, 0.1 * seq, 0.5, 0.0)
    assert receiver.drain() == (4, 0.4, 0.5, 0.0)
    assert receiver.drain() is None
    sender.close()
    receiver.close()


def test_a_channel_nobody_reads_drops_controls_and_never_blocks() -> None:
    sender, sock = control_pair()
    receiver = ControlReceiver(sock)
    sent = [sender.send(seq, 0.0, 1.0, 0.0) for seq in range(100_000)]
    assert sent[0] and not all(sent)  # some queued, then the full buffer dropped the rest
    newest = receiver.drain()
    assert newest is not None and newest[0] == sum(sent) - 1  # the newest that was queued
    assert sender.send(100_000, 0.2, 0.3, 0.0)  # room again once read
    assert receiver.drain() == (100_000, 0.2, 0.3, 0.0)
    sender.close()
    receiver.close()


def test_a_gone_worker_is_a_dropped_control_not_an_error() -> None:
    sender, sock = control_pair()
    sock.close()
    assert sender.send(1, 0.0, 0.0, 0.0) is False
    sender.close()
    assert sender.send(2, 0.0, 0.0, 0.0) is False


def test_a_trial_runner_takes_its_controls_from_the_channel(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """No thread of the worker calls set_control: the runner's own thread drains the channel
    before each tick, and the samples carry what was sent."""
    monkeypatch.setattr(tick_tuning, "lock_memory", lambda: False)  # not in the test process
    sim = Simulation(make_task("racing", time_limit=2.0))
    sender, sock = control_pair()
    receiver = ControlReceiver(sock)
    rows: list = []
    ended = threading.Event()

    class Sink:
        overflowed = False

        def add(self, row: object) -> None:
            rows.append(row)

    r = TrialRunner(
        sim,
        make_policy("none", sim.task),
        RunnerConfig(trial_id=1, time_limit_s=2.0, countdown_s=0.0, time_scale=4.0),
        Sink(),
        lambda result: ended.set(),
        controls=receiver,  # as a worker's ParticipantHost gives it
    )
    sender.send(-5, 1.0, 1.0, 1.0)  # waited since an earlier trial: dropped at the start
    r.start()
    seq = 0
    while not ended.is_set():
        sender.send(seq, 0.25 if seq < 40 else -0.5, 0.8, 0.0)
        seq += 1
        ended.wait(0.003)
    r.join(5.0)
    sim.close()
    steer = [row.steer_raw for row in rows]
    assert len(steer) == 120 and set(steer) <= {0.0, 0.25, -0.5}
    assert steer[-1] == -0.5 and 0.25 in steer  # each control reached the tick, in order
    assert steer.index(-0.5) > steer.index(0.25)
    receiver.close()
    sender.close()
