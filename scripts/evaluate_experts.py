"""Evaluate the experts alone (`python scripts/evaluate_experts.py racing|parking`):
racing — one lap per expert trajectory: lap time, the recorded lap and the velocity profile's
ideal, collisions; parking — every in- and out-of-distribution start (8 each): success,
parking time, collisions (NMPC solved inline, so the run is deterministic)."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from server.assist.params import AssistParams


def racing() -> list[dict[str, Any]]:
    from server.control.racing_expert import RacingExpert
    from server.sim.raceline import expert_lines, lap_time, speed_profile
    from server.sim.racing import RacingTask
    from server.sim.simulation import Simulation

    task = RacingTask()
    sim = Simulation(task, seed=0)
    rows = []
    for k, (name, off, grip) in enumerate(expert_lines(task)):
        xy = task.track.offset_line(off)
        ideal = lap_time(xy, speed_profile(xy, task.params, grip))
        ex = RacingExpert(AssistParams(), line=k)
        info = sim.reset()
        ex.reset(sim)
        while not info.done:
            info = sim.step(ex.control(sim))
        rows.append(
            {
                "line": name,
                "lap_s": info.outcome["lap_time"],
                "recorded_s": float(task.expert_trajectories[k][-1, 0]),
                "ideal_s": ideal,
                "collisions": info.collisions,
            }
        )
    return rows


def parking() -> list[dict[str, Any]]:
    from server.control.parking_expert import ParkingExpert
    from server.sim.parking import ParkingTask
    from server.sim.simulation import Simulation

    task = ParkingTask()
    sim = Simulation(task, seed=0)
    ex = ParkingExpert(AssistParams(nmpc_sync=True))
    rows = []
    for kind in ("in_distribution", "out_of_distribution"):
        for k, st in enumerate(task.start_states(kind, 8)):
            info = sim.reset(options={"state": st})
            ex.reset(sim)
            while not info.done:
                info = sim.step(ex.control(sim))
            rows.append(
                {
                    "start": f"{kind}[{k}]",
                    "yaw_deg": float(np.rad2deg(st[2])),
                    "parked": info.outcome["parked"],
                    "parking_s": info.outcome["parking_time"],
                    "trial_s": info.t,
                    "collisions": info.collisions,
                }
            )
    ex.close()
    return rows


if __name__ == "__main__":
    from server.bench.report import table

    which = sys.argv[1] if len(sys.argv) > 1 else ""
    if which not in ("racing", "parking"):
        raise SystemExit("usage: python scripts/evaluate_experts.py racing|parking")
    result = racing() if which == "racing" else parking()
    print(table(result))
    if which == "parking":
        for kind in ("in_distribution", "out_of_distribution"):
            sub = [r for r in result if str(r["start"]).startswith(kind)]
            ok = [r for r in sub if r["parked"] and r["collisions"] == 0]
            times = [float(r["parking_s"]) for r in ok]
            print(
                f"{kind}: success {len(ok)}/{len(sub)}, mean parking time "
                f"{np.mean(times) if times else float('nan'):.2f} s"
            )
