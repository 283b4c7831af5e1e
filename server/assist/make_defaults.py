"""Make the default phi_zpd estimators shipped in server/assist/data/ (`python -m
server.assist.make_defaults racing|parking`).

Until synthetic novices exist they come from perturbed-expert rollouts: the NoisyNovice
(server/assist/novice.py) drives alone (unassisted, rho_ua) and blended with the expert at
alpha = 0.8 (assisted, rho_sa). The rollouts are written as the storage layer's sample columns
and trained by the same code as `psnlab zpd train` (server/assist/train.py)."""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np
import pandas as pd

from server.assist.blending import blend_continuous
from server.assist.novice import NoisyNovice
from server.assist.params import AssistParams
from server.assist.train import train_from_frames
from server.assist.zpd import default_path


def record(sim: Any, driver: Any, expert: Any | None, alpha: float, trial_id: int,
           options: dict[str, Any] | None) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Drive one trial: the novice alone (expert None) or blended with the expert."""
    info = sim.reset(options=options)
    driver.reset(sim)
    if expert is not None:
        expert.reset(sim)
    rows = []
    while not info.done:
        u = driver.control(sim)
        if expert is not None:
            u = blend_continuous(u, expert.control(sim), alpha)
        s = info.state
        info = sim.step(u)
        rows.append((trial_id, info.tick, info.t, s[0], s[1], s[2], s[3], s[4], s[5],
                     bool(info.collision)))
    df = pd.DataFrame(rows, columns=["trial_id", "tick", "t", "x", "y", "yaw", "vx", "vy",
                                     "yaw_rate", "collision"])
    o = info.outcome
    metrics = {"collisions": info.collisions, "lap_time_s": o.get("lap_time"),
               "parking_time_s": o.get("parking_time"), "success": bool(o.get("parked", False))}
    return df, metrics


def make_racing(n_each: int = 3) -> dict[str, Any]:
    from server.control.racing_expert import RacingExpert
    from server.sim.racing import RacingTask
    from server.sim.simulation import Simulation

    task = RacingTask()
    sim = Simulation(task, seed=0)
    p = AssistParams()
    frames, trials = [], []
    tid = 0
    for k in range(n_each):
        for assisted in (True, False):
            tid += 1
            # over-driving by 10-20 %: the novice loses the car where the expert is at the limit
            novice = NoisyNovice(RacingExpert(p.model_copy(update={"speed_scale": 1.1 + 0.05 * k}),
                                              line=k % 5), seed=tid)
            expert = RacingExpert(p) if assisted else None
            df, m = record(sim, novice, expert, p.alpha, tid, None)
            frames.append(df)
            trials.append({"trial_id": tid, "assistance": "blended" if assisted else "none",
                           "metrics": m})
            print(f"racing trial {tid} {'assisted' if assisted else 'unassisted'}: {m}",
                  flush=True)
    est, prov = train_from_frames("racing", pd.DataFrame(trials), pd.concat(frames))
    return {"estimator": est.to_dict(), "provenance": {**prov, "source": "perturbed-expert "
            "rollouts (server/assist/make_defaults.py)", "trial_metrics": trials}}


class ScriptedParker:
    """The sim's scripted two-arc manoeuvre as the novice's base skill (cheaper than a second
    NMPC): the novice perturbs it, the NMPC expert assists."""

    def reset(self, sim: Any) -> None:
        from server.sim.parking_script import ParkingManeuver

        self.m = ParkingManeuver(sim.task.spot, sim.params)

    def control(self, sim: Any) -> np.ndarray:
        return np.asarray(self.m(np.asarray(sim.state)), float)

    def close(self) -> None:
        pass


def make_parking(time_limit: float = 45.0) -> dict[str, Any]:
    from server.control.parking_expert import ParkingExpert
    from server.sim.parking import ParkingTask
    from server.sim.simulation import Simulation

    task = ParkingTask(time_limit=time_limit)
    sim = Simulation(task, seed=0)
    p = AssistParams(nmpc_sync=True)
    frames, trials = [], []
    tid = 0
    for k in range(len(task.parking_start_candidates)):
        for assisted in (True, False):
            tid += 1
            novice = NoisyNovice(ScriptedParker(), seed=tid, steer_noise=0.3, steer_gain=0.7,
                                 lag=0.4)
            expert = ParkingExpert(p, synchronous=True) if assisted else None
            df, m = record(sim, novice, expert, p.alpha, tid, {"start": "candidate", "index": k})
            novice.close()
            if expert is not None:
                expert.close()
            frames.append(df)
            trials.append({"trial_id": tid, "assistance": "blended" if assisted else "none",
                           "metrics": m})
            print(f"parking trial {tid} from candidate {k} "
                  f"{'assisted' if assisted else 'unassisted'}: {m}", flush=True)
    est, prov = train_from_frames("parking", pd.DataFrame(trials), pd.concat(frames))
    return {"estimator": est.to_dict(), "provenance": {**prov, "source": "perturbed-expert "
            "rollouts (server/assist/make_defaults.py)", "trial_metrics": trials}}


def refit_parking() -> dict[str, Any]:
    """Refit the parking table from the trial outcomes stored with the shipped default (each
    trial's state is its start-of-parking candidate, so no rollout needs repeating)."""
    from server.sim.parking import ParkingTask

    old = json.loads(default_path("parking").read_text())
    trials = old["provenance"]["trial_metrics"]
    cands = ParkingTask().parking_start_candidates
    rows = []
    for t in trials:
        k = (int(t["trial_id"]) - 1) // 2  # make_parking's order: candidate k, assisted, not
        s = cands[k]
        rows.append({"trial_id": t["trial_id"], "tick": 0, "t": 0.0, "x": s[0], "y": s[1],
                     "yaw": s[2], "vx": 0.0, "vy": 0.0, "yaw_rate": 0.0, "collision": False})
    est, prov = train_from_frames("parking", pd.DataFrame(trials), pd.DataFrame(rows))
    return {"estimator": est.to_dict(), "provenance": {**old["provenance"], **prov,
                                                       "refit": "table refitted on new grid"}}


def main(task: str) -> None:
    if task == "parking-refit":
        out, task = refit_parking(), "parking"
    else:
        out = make_racing() if task == "racing" else make_parking()
    path = default_path(task)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, default=lambda o: float(o) if isinstance(o, np.floating)
                               else str(o)))
    print(f"wrote {path}")


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in ("racing", "parking", "parking-refit"):
        raise SystemExit("usage: python -m server.assist.make_defaults racing|parking|"
                         "parking-refit")
    main(sys.argv[1])
