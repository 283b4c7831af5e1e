"""`psnlab bench sim`: the simulation's speed, measured side by side in one run, single core
(CPU time of this process, best of 3; wall-clock rates in the notes).

- ticks_per_s: one racing Simulation (vehicle model + pybullet sweep ray + closest-point contacts
  + lap logic) replaying expert 0's recorded controls;
- snapshot_restore_us: Simulation.snapshot() + restore();
- pybullet_save_restore_us: pybullet saveState + restoreState on the same world (for comparison);
- rollout_b5_t60_ms: Simulation.rollout_open_loop of 5 candidates x 60 ticks with collision checks;
- pybullet_racecar_ticks_per_s: pybullet_data's racecar URDF on a plane, stepped at our tick."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

CLOCK = time.process_time  # CPU seconds of this (single-threaded) process: the cost on one
# core, robust to the other processes sharing the machine; wall-clock rates are printed beside


def _best_of(fn, reps: int, rounds: int = 3, clock=CLOCK) -> float:
    """Seconds per call, best of `rounds`."""
    best = np.inf
    for _ in range(rounds):
        t0 = clock()
        for _ in range(reps):
            fn()
        best = min(best, (clock() - t0) / reps)
    return float(best)


def _sim_ticks_per_s(sim, controls: np.ndarray, clock=CLOCK) -> float:
    best = 0.0
    for _ in range(3):
        sim.reset()
        t0 = clock()
        for u in controls:
            sim.step(u)
        best = max(best, len(controls) / (clock() - t0))
    return best


def racecar_ticks_per_s(dt: float, ticks: int, clock=CLOCK) -> float:
    """pybullet's bundled racecar stepped on one core, best of 3: code none of ours touches, so
    also a reference of the machine's speed (`bench load` reports it beside its CPU figures)."""
    import pybullet as p
    import pybullet_data

    cid = p.connect(p.DIRECT)
    try:
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(dt, physicsClientId=cid)
        p.loadURDF("plane.urdf", physicsClientId=cid)
        car = p.loadURDF("racecar/racecar.urdf", [0, 0, 0.2], physicsClientId=cid)
        wheels, steering = [2, 3, 5, 7], [4, 6]  # joint indices in the bundled racecar

        def tick() -> None:
            for w in wheels:
                p.setJointMotorControl2(
                    car, w, p.VELOCITY_CONTROL, targetVelocity=20.0, force=10.0, physicsClientId=cid
                )
            for s in steering:
                p.setJointMotorControl2(
                    car, s, p.POSITION_CONTROL, targetPosition=0.1, physicsClientId=cid
                )
            p.stepSimulation(physicsClientId=cid)

        return 1.0 / _best_of(tick, ticks, clock=clock)
    finally:
        p.disconnect(physicsClientId=cid)


def main(json_out: bool = False) -> dict:
    from server.bench.report import emit
    from server.sim.racing import RacingTask
    from server.sim.simulation import Simulation

    task = RacingTask()
    sim = Simulation(task)
    expert = task.expert_trajectories[0]
    controls = np.repeat(expert[:, 5:8], 3, axis=0)[:6000]  # 20 Hz record -> 60 Hz ticks
    sim.rollout_open_loop(np.zeros((5, 60, 3)))  # compile and warm up
    ticks_per_s = _sim_ticks_per_s(sim, controls)
    wall_ticks_per_s = _sim_ticks_per_s(sim, controls, time.perf_counter)
    collisions = sim.collisions

    sim.reset()
    for u in controls[:1800]:  # mid-corner state for the snapshot and rollout measurements
        sim.step(u)

    def snap_restore() -> None:
        sim.restore(sim.snapshot())

    snapshot_us = _best_of(snap_restore, 2000) * 1e6

    def pb_save_restore() -> None:
        sid = sim.world.save_state()
        sim.world.restore_state(sid)
        sim.world.remove_state(sid)

    pybullet_us = _best_of(pb_save_restore, 20) * 1e6
    rng = np.random.default_rng(0)
    cand = np.clip(
        np.repeat(controls[1800:1860][None], 5, axis=0) + rng.normal(0, 0.1, (5, 60, 3)),
        [-1, 0, 0],
        [1, 1, 1],
    )
    rollout_ms = _best_of(lambda: sim.rollout_open_loop(cand), 200) * 1e3
    racecar = racecar_ticks_per_s(sim.dt, 3000)
    racecar_wall = racecar_ticks_per_s(sim.dt, 3000, time.perf_counter)
    bodies = len(sim.world.obstacles)
    sim.close()

    rows: list[dict[str, Any]] = [
        {
            "metric": "ticks_per_s",
            "value": ticks_per_s,
            "goal": ">= 20000",
            "note": f"racing, {len(controls)} ticks, {collisions} collisions, {bodies} bodies; "
            f"wall clock {wall_ticks_per_s:,.0f}/s",
        },
        {
            "metric": "snapshot_restore_us",
            "value": snapshot_us,
            "goal": "<= 50",
            "note": "Simulation.snapshot + restore",
        },
        {
            "metric": "pybullet_save_restore_us",
            "value": pybullet_us,
            "goal": "(compare)",
            "note": "saveState + restoreState, same world",
        },
        {
            "metric": "rollout_b5_t60_ms",
            "value": rollout_ms,
            "goal": "<= 2",
            "note": "open loop, collision checks",
        },
        {
            "metric": "pybullet_racecar_ticks_per_s",
            "value": racecar,
            "goal": "(compare)",
            "note": f"racecar.urdf, stepSimulation at 60 Hz; wall clock {racecar_wall:,.0f}/s",
        },
    ]
    summary = {r["metric"]: round(float(r["value"]), 3) for r in rows}
    return emit("sim", rows, summary, json_out)


if __name__ == "__main__":
    main(json_out=True)
