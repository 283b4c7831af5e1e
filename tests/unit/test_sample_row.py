"""The sample row is named once (`sample_row.SampleRow`): the runner fills each column by name, and
what lands in a column is what the runner measured (checked against its own metric arrays and
the control it was sent)."""

from __future__ import annotations

import math
import threading

import pytest

from server.assist.policy import make_policy
from server.sim import Simulation, make_task
from server.storage.models import Sample
from server.storage.sample_row import SAMPLE_COLUMNS, SampleRow
from server.study import tick_tuning
from server.study.runner import RunnerConfig, TrialResult, TrialRunner


class Sink:
    overflowed = False

    def __init__(self) -> None:
        self.rows: list[SampleRow] = []

    def add(self, row: SampleRow) -> None:
        self.rows.append(row)


def test_the_row_is_the_tables_columns() -> None:
    assert SAMPLE_COLUMNS == SampleRow._fields
    assert SAMPLE_COLUMNS == tuple(c.name for c in Sample.__table__.columns)


def test_the_runner_fills_each_column_with_its_value(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tick_tuning, "lock_memory", lambda: False)  # not in the test process
    sim = Simulation(make_task("racing", time_limit=1.0))
    sink, ended = Sink(), threading.Event()
    results: list[TrialResult] = []

    def on_end(res: TrialResult) -> None:
        results.append(res)
        ended.set()

    # One control for the whole trial: the watchdog (60 s) never replaces it.
    cfg = RunnerConfig(trial_id=7, time_limit_s=1.0, countdown_s=0.0, watchdog_s=60.0)
    r = TrialRunner(sim, make_policy("none", sim.task), cfg, sink, on_end)
    r.set_control(0, 0.25, 0.75, 0.0)
    r.start()
    try:
        assert ended.wait(60.0)
        r.join(5.0)
    finally:
        sim.close()
    rows, arrays = sink.rows, results[0].arrays
    assert len(rows) == len(arrays["t"]) == 60
    for k, row in enumerate(rows):
        assert type(row) is SampleRow and row.trial_id == 7 and row.tick == k + 1
        assert (row.steer_raw, row.throttle_raw, row.brake_raw) == (0.25, 0.75, 0.0)
        assert (row.steer, row.throttle, row.brake) == (
            arrays["steer"][k],
            arrays["throttle"][k],
            arrays["brake"][k],
        )
        assert (row.t, row.x, row.y, row.yaw, row.yaw_rate) == (
            arrays["t"][k],
            arrays["x"][k],
            arrays["y"][k],
            arrays["yaw"][k],
            arrays["yaw_rate"][k],
        )
        # world-frame velocity in the row, body-frame in the arrays: the same speed
        assert math.hypot(row.vx, row.vy) == pytest.approx(
            math.hypot(arrays["vx"][k], arrays["vy"][k])
        )
        assert (row.z, row.pitch, row.roll, row.vz) == (0.0, 0.0, 0.0, 0.0)
        assert row.alpha == 0.0 and row.collision is bool(arrays["collision"][k] == 1.0)
        assert (row.candidate, row.goal_x, row.goal_y) == (None, None, None)
        # the drivers get Python values, never numpy scalars
        assert all(v is None or type(v) in (int, float, bool) for v in row)
    assert rows[-1].x != rows[0].x  # it drove: the pose columns are not constant
