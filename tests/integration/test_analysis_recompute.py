"""Recomputing trial metrics from logged samples with server/sim/metrics.py: an expert lap
logged as a trial gets the expert's lap time, a DTW of ~0 to the experts and its collisions."""

from __future__ import annotations

import numpy as np
import pytest

import analysis
from analysis.recompute import compare, make_task, recompute
from analysis.synth import SynthSpec, make_database
from server.sim import metrics
from server.storage import db
from server.storage.models import SAMPLE_COLUMNS
from server.storage.samples import write_rows


def test_expert_lap_recomputes_to_the_experts_metrics(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    (made,) = make_database(url, SynthSpec(task="racing", n_per_condition=1, samples_per_trial=0))
    data = analysis.load(url)
    task = make_task(data)
    e = task.expert_trajectories[0]
    n = len(e)
    cols = {c: np.zeros(n) for c in SAMPLE_COLUMNS}
    tid = int(data.trials["trial_id"].iloc[2])
    cols.update(
        trial_id=np.full(n, tid),
        tick=np.arange(n),
        t=e[:, 0],
        x=e[:, 1],
        y=e[:, 2],
        yaw=e[:, 4],
        vx=e[:, 3] * np.cos(e[:, 4]),
        vy=e[:, 3] * np.sin(e[:, 4]),
        steer=e[:, 5],
        throttle=e[:, 6],
        brake=e[:, 7],
    )
    collision = np.zeros(n, dtype=bool)
    collision[[100, 101, 102, 900]] = True  # two onsets
    cols["collision"] = collision
    rows = list(zip(*[cols[c].tolist() for c in SAMPLE_COLUMNS], strict=True))
    rows = [(int(r[0]), int(r[1]), *r[2:21], bool(r[21]), None, None, None) for r in rows]
    engine = db.make_engine(url)
    write_rows(engine, rows)
    engine.dispose()

    again = recompute(data).set_index("trial_id")
    assert list(again.index) == [tid]  # only trials with samples
    r = again.loc[tid]
    assert r["collisions"] == 2
    assert r["dtw"] == pytest.approx(0.0, abs=1e-6)
    expected_lap = metrics.lap_time(e[:, 0], e[:, 1], e[:, 2], task)
    assert expected_lap is not None and r["lap_time_s"] == pytest.approx(expected_lap)
    assert r["jerk"] == pytest.approx(metrics.control_jerk(e[:, 0], e[:, 5], e[:, 6], e[:, 7]))
    diff = compare(data).set_index("metric")
    assert diff.loc["collisions", "recomputed"] == 2
    assert np.isfinite(diff.loc["dtw", "stored"])  # the generated study's stored value
