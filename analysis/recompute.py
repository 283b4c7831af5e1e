"""Recompute per-trial metrics from the logged samples with the server's own implementation
(`server/sim/metrics.py`), e.g. to audit the stored values or after a metric definition changes.
The stored metrics (computed at trial end) remain the normal path of the analysis.

Control jerk uses the applied controls (steer, throttle, brake); in the unassisted baseline and
evaluation trials, which the learning gains use, these equal the participant's raw inputs."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from analysis.dataset import StudyData

COLUMNS = ["t", "x", "y", "yaw", "vx", "vy", "steer", "throttle", "brake", "collision"]


def make_task(data: StudyData) -> Any:
    """The study's task object, built from its protocol as the server built it."""
    from server.sim import make_task as _make_task
    from server.study.protocol import Protocol

    protocol = data.study.get("protocol")
    kwargs = Protocol.model_validate(protocol).task_kwargs() if protocol else {}
    return _make_task(data.task, **kwargs)


def trial_metrics(samples: pd.DataFrame, task_name: str, task: Any) -> dict[str, Any]:
    """Metrics of one trial from its samples (rows in tick order)."""
    from server.sim import metrics

    s = {c: samples[c].to_numpy(dtype=float) for c in COLUMNS if c != "collision"}
    out: dict[str, Any] = {"collisions": metrics.collisions(samples["collision"].to_numpy(bool))}
    if task_name == "racing":
        out["lap_time_s"] = metrics.lap_time(s["t"], s["x"], s["y"], task)
        out["dtw"] = metrics.dtw_to_experts(s["x"], s["y"], task.expert_trajectories)[0]
        out["jerk"] = metrics.control_jerk(s["t"], s["steer"], s["throttle"], s["brake"])
    elif task_name == "parking":
        pt = metrics.parking_time(s["t"], s["x"], s["y"], s["yaw"], s["vx"], s["vy"], task)
        out["parking_time_s"] = pt
        out["success"] = pt is not None
    else:
        raise ValueError(f"unknown task {task_name!r}")
    return out


def recompute(data: StudyData, trial_ids: Iterable[int] | None = None) -> pd.DataFrame:
    """One row per trial with samples: trial_id and the recomputed metrics."""
    task = make_task(data)
    ids = list(data.trials["trial_id"] if trial_ids is None else trial_ids)
    rows = []
    for chunk in data.iter_samples(chunk_rows=200_000, columns=COLUMNS, trial_ids=ids):
        for tid, g in chunk.groupby("trial_id", sort=True):
            rows.append((int(tid), g))
    # a trial can straddle two chunks: join its pieces before computing
    pieces: dict[int, list[pd.DataFrame]] = {}
    for tid, g in rows:
        pieces.setdefault(tid, []).append(g)
    out = []
    for tid, parts in pieces.items():
        g = pd.concat(parts, ignore_index=True)
        out.append({"trial_id": tid, **trial_metrics(g, data.task, task)})
    return pd.DataFrame(out)


def compare(data: StudyData, trial_ids: Iterable[int] | None = None) -> pd.DataFrame:
    """Stored against recomputed metrics, one row per trial x metric, with the difference."""
    again = recompute(data, trial_ids).set_index("trial_id")
    stored = data.trials.set_index("trial_id")
    rows = []
    for m in again.columns:
        for tid, v in again[m].items():
            sv = stored.at[tid, m] if m in stored.columns else None
            a = np.nan if v is None else float(v)
            b = np.nan if sv is None or sv is pd.NA else float(sv)
            rows.append(
                {"trial_id": tid, "metric": m, "stored": b, "recomputed": a, "difference": a - b}
            )
    return pd.DataFrame(rows)
