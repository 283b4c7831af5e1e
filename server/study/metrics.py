"""A trial's outcome metrics at its end, from the runner's arrays, by the one implementation
in server/sim/metrics.py (the analysis uses the same functions)."""

from __future__ import annotations

from typing import Any

from server.study.runner import TrialResult


def trial_metrics(task: str, result: TrialResult) -> dict[str, Any]:
    a, o = result.arrays, result.outcome
    collisions = int(a["collision"].sum()) if len(a["collision"]) else 0
    out: dict[str, Any] = {"collisions": collisions, "ticks": result.ticks,
                           "sim_time_s": round(result.sim_time_s, 4),
                           "completed": result.end_reason == "finished"}
    if task == "racing":
        out["lap_time_s"] = o.get("lap_time") if result.end_reason == "finished" else None
    else:
        out["success"] = bool(o.get("parked", False)) and result.end_reason == "finished"
        out["parking_time_s"] = result.sim_time_s if out["success"] else None
    return out
