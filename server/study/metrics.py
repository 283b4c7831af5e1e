"""A trial's outcome metrics at its end, from the runner's arrays, by the one implementation in
server/sim/metrics.py (the analysis recomputes with the same functions)."""

from __future__ import annotations

from typing import Any

from server.sim import metrics as m
from server.study.runner import TrialResult


def task_completed(task: Any, outcome: dict[str, Any]) -> bool:
    """Whether the participant did the task: every lap of the protocol driven (racing), or the
    car parked (parking). Not the trial's `status`, which also counts a trial that timed out."""
    if task.name == "racing":
        return int(outcome.get("laps") or 0) >= task.laps
    return bool(outcome.get("parked"))


def trial_metrics(task: Any, result: TrialResult) -> dict[str, Any]:
    """Metrics of a racing or parking trial; `task` is the simulation's task object."""
    a = result.arrays
    out: dict[str, Any] = {
        "collisions": m.collisions(a["collision"]),
        "ticks": result.ticks,
        "sim_time_s": round(result.sim_time_s, 4),
        "task_completed": task_completed(task, result.outcome),
    }
    if len(a["t"]) < 3:
        return out
    out["jerk"] = m.control_jerk(a["t"], a["steer"], a["throttle"], a["brake"])
    if task.name == "racing":
        out["lap_time_s"] = m.lap_time(a["t"], a["x"], a["y"], task)
        out["dtw"], out["dtw_expert"] = m.dtw_to_experts(a["x"], a["y"], task.expert_trajectories)
    else:
        out["parking_time_s"] = m.parking_time(
            a["t"], a["x"], a["y"], a["yaw"], a["vx"], a["vy"], task
        )
        out["success"] = out["parking_time_s"] is not None
    return out
