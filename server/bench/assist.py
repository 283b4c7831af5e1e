"""`psnlab bench assist`: PSN decision time (racing beam search), NMPC solve time, and ticks
missed over a parking trial run at real-time pace (60 Hz, the NMPC in its process beside the tick).

PSNLAB_BENCH_ASSIST_SECONDS shortens the real-time run (default 180 s, the paper's 3 minutes).
ticks_missed counts ticks finished after their deadline (any cause, including the OS waking the
process late on a busy machine); ticks_overrun counts ticks whose own work took longer than a
tick (the policy's share).

Every late tick gets its likely cause (server/study/tick_causes.py): the table of late ticks by
cause and each late tick's measurements are printed, and the JSON line carries `late_causes`,
`late_root_causes` (a `backlog` tick counted under the cause of the late tick that started its
run) and `late_ticks`. The tick loop runs as the trial runner's: memory locked, a short switch
interval, the warm-up, and a real-time tick thread where permitted."""

from __future__ import annotations

import gc
import os
import sys
import time
from collections import Counter
from typing import Any

import numpy as np

from server.bench.report import emit, table
from server.study.tick_causes import ProcFile, schedstat_seconds


def _racing_decisions(sim_seconds: float = 40.0) -> tuple[list[float], list[float]]:
    from server.assist.policy import make_policy
    from server.sim.racing import RacingTask
    from server.sim.simulation import Simulation

    sim = Simulation(RacingTask(), seed=0)
    pol = make_policy("psn", "racing", {})
    info = sim.reset()
    pol.reset(sim)
    rng = np.random.default_rng(0)
    tick_ms, u = [], np.zeros(3)
    for _ in range(int(sim_seconds / sim.dt)):
        if info.done:
            break
        u = np.array([np.clip(0.9 * u[0] + rng.normal(0, 0.2), -1, 1), 0.9, 0.0])
        t0 = time.perf_counter()
        d = pol.act(sim, u)
        tick_ms.append((time.perf_counter() - t0) * 1000.0)
        info = sim.step(d.applied)
    pol.close()
    return pol.decision_ms, tick_ms  # type: ignore[attr-defined]  # (RacingPSN)


class _SolverCPU(ProcFile):
    """The NMPC process's CPU time so far, in seconds (its /proc/PID/schedstat); 0 without
    /proc."""

    def __init__(self, pid: int) -> None:
        super().__init__(f"/proc/{pid}/schedstat")

    def __call__(self) -> float:
        t = schedstat_seconds(self)
        return t[0] if t else 0.0


def _parking_realtime(seconds: float) -> dict[str, Any]:
    from server.assist.policy import make_policy
    from server.sim.parking import ParkingTask
    from server.sim.simulation import Simulation
    from server.study.tick_causes import TickProbe
    from server.study.tick_tuning import (
        SWITCH_INTERVAL_S,
        lock_memory,
        normal_thread,
        realtime_tick_thread,
        warm_up,
    )

    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as the trial runner sets them
    lock_memory()
    task = ParkingTask()
    sim = Simulation(task, seed=0)
    # blended: the NMPC runs in its process beside the tick exactly as under psn, and with the
    # (silent) user the expert's 80 % share still parks the car
    pol = make_policy("blended", "parking", {})
    starts = [
        *task.start_states("in_distribution", 4),
        *task.start_states("out_of_distribution", 4),
    ]
    dt = sim.dt
    n_ticks = int(round(seconds / dt))
    missed, late_ms, work_ms, trials, parked = 0, [0.0], [], 0, 0
    info = warm_up(sim, pol, 0, {"state": starts[0]})  # as the trial runner starts a trial
    # Every tick measured; each late one gets its cause (server/study/tick_causes.py). The
    # solver's socket I/O in the tick is timed as its own component.
    probe = TickProbe(("policy", "sim"))
    worker = pol.expert.worker  # type: ignore[attr-defined]
    worker.submit = probe.wrap(worker.submit)
    worker.latest = probe.wrap(worker.latest)
    solver_cpu = _SolverCPU(worker._proc.pid)
    solves_at_trial = 0
    realtime = realtime_tick_thread()  # as the trial runner's tick thread runs
    try:
        start = time.perf_counter()
        for k in range(n_ticks):
            deadline = start + (k + 1) * dt
            t0 = time.perf_counter()
            if info.done:
                parked += int(bool(info.outcome.get("parked")))
                trials += 1
                gc.unfreeze()
                info = warm_up(sim, pol, 0, {"state": starts[trials % len(starts)]})
                solves_at_trial = len(worker.solve_ms)
                # The trial runner resets between trials, before the countdown, and starts the
                # clock after it: re-anchor the schedule here likewise, so a reset is not a tick.
                start = time.perf_counter() - k * dt
                deadline = start + (k + 1) * dt
                t0 = time.perf_counter()
            state = (
                "building"
                if worker._busy and not worker.solve_ms
                else ("solving" if worker._busy else "idle")
            )
            c0 = solver_cpu()
            probe.begin(deadline - dt, t0)
            d = pol.act(sim, np.zeros(3))
            probe.mark()
            info = sim.step(d.applied)
            now = probe.mark()  # the tick's end, as the probe judges it late
            work_ms.append((now - t0) * 1000.0)
            rec = probe.end(
                k,
                deadline,
                trial=trials,
                solver_state=state,
                solves_in_trial=len(worker.solve_ms) - solves_at_trial,
            )
            if rec is not None:  # the solver's CPU time meanwhile (context)
                rec["solver_cpu_ms"] = round((solver_cpu() - c0) * 1e3, 3)
            if now > deadline:
                missed += 1
                late_ms.append((now - deadline) * 1000.0)
            else:
                time.sleep(max(deadline - time.perf_counter(), 0.0))
    finally:
        normal_thread()
        probe.close()
        solver_cpu.close()
    gc.unfreeze()
    solve = list(pol.expert.solve_ms)  # type: ignore[attr-defined]
    pol.close()
    over = int(np.sum(np.asarray(work_ms) > dt * 1000.0))
    return {
        "ticks": n_ticks,
        "ticks_missed": missed,
        "late_ms_max": max(late_ms),
        "ticks_overrun": over,
        "tick_work_ms_p99": float(np.percentile(work_ms, 99)),
        "nmpc_solves": len(solve),
        "nmpc_solve_ms_p50": float(np.median(solve)) if solve else float("nan"),
        "nmpc_solve_ms_p99": float(np.percentile(solve, 99)) if solve else float("nan"),
        "nmpc_first_solve_ms": solve[0] if solve else float("nan"),
        "parking_trials_finished": trials,
        "parked": parked,
        "tick_thread_realtime": realtime,
        "late_causes": dict(probe.causes.most_common()),
        "late_root_causes": _root_causes(probe.late),
        "late_ticks": probe.late,
        "gc_collections": probe.gc_collections,
    }


def _root_causes(late: list[dict[str, Any]]) -> dict[str, int]:
    """Late ticks by the cause of the tick that started their run of late ticks."""
    cause_of = {r["tick"]: r["cause"] for r in late}
    roots: Counter[str] = Counter(
        cause_of.get(r["after"], "backlog") if r["cause"] == "backlog" else r["cause"] for r in late
    )
    return dict(roots.most_common())


LATE_COLUMNS = (
    "tick",
    "late_ms",
    "cause",
    "work_ms",
    "after",
    "backlog_ms",
    "wakeup_ms",
    "wakeup_runq_ms",
    "policy_ms",
    "sim_ms",
    "solver_ms",
    "gc_ms",
    "preempted_ms",
    "off_cpu_ms",
    "majflt",
    "minflt",
    "nivcsw",
    "solver_state",
    "solver_cpu_ms",
    "steal_ms",
)


def _print_late(rt: dict[str, Any]) -> None:
    """The late ticks by cause, then each late tick (the first 40) with what was measured."""
    late = rt["late_ticks"]
    print(f"late ticks by cause ({rt['ticks_missed']} late of {rt['ticks']}):")
    causes, roots = rt["late_causes"], rt["late_root_causes"]
    rows = [{"cause": c, "ticks": n, "by root cause": roots.get(c, 0)} for c, n in causes.items()]
    print(table(rows) if causes else "(none)")
    if late:
        print(table([{c: r.get(c, "") for c in LATE_COLUMNS} for r in late[:40]]))
    print()


def main(json_out: bool = False) -> None:
    seconds = float(os.environ.get("PSNLAB_BENCH_ASSIST_SECONDS", "180"))
    dec, tick = _racing_decisions()
    rt = _parking_realtime(seconds)
    _print_late(rt)
    summary = {
        "psn_decision_ms_p50": float(np.median(dec)),
        "psn_decision_ms_p99": float(np.percentile(dec, 99)),
        "psn_decisions": len(dec),
        "psn_tick_ms_p50": float(np.median(tick)),
        "psn_tick_ms_p99": float(np.percentile(tick, 99)),
        "nmpc_solve_ms_p50": rt["nmpc_solve_ms_p50"],
        "nmpc_solve_ms_p99": rt["nmpc_solve_ms_p99"],
        "ticks_missed": rt["ticks_missed"],
        "realtime_seconds": seconds,
        "realtime_ticks": rt["ticks"],
        "realtime_tick_work_ms_p99": rt["tick_work_ms_p99"],
        "realtime_late_ms_max": rt["late_ms_max"],
        "ticks_overrun": rt["ticks_overrun"],
        "load_average_1min": os.getloadavg()[0],
        "parking_trials_finished": rt["parking_trials_finished"],
        "parked": rt["parked"],
        "nmpc_first_solve_ms": rt["nmpc_first_solve_ms"],
        "gc_collections": rt["gc_collections"],
        "tick_thread_realtime": rt["tick_thread_realtime"],
        "late_causes": rt["late_causes"],
        "late_root_causes": rt["late_root_causes"],
        "late_ticks": rt["late_ticks"],
    }
    rows = [
        {"metric": "psn_decision_ms_p50", "value": summary["psn_decision_ms_p50"], "goal": "<= 5"},
        {"metric": "psn_decision_ms_p99", "value": summary["psn_decision_ms_p99"], "goal": "<= 12"},
        {
            "metric": "psn_tick_ms_p50 (act, incl. decisions)",
            "value": summary["psn_tick_ms_p50"],
            "goal": "",
        },
        {"metric": "nmpc_solve_ms_p50", "value": summary["nmpc_solve_ms_p50"], "goal": ""},
        {"metric": "nmpc_solve_ms_p99", "value": summary["nmpc_solve_ms_p99"], "goal": ""},
        {
            "metric": f"ticks_missed ({seconds:.0f} s at 60 Hz)",
            "value": rt["ticks_missed"],
            "goal": "0",
        },
        {
            "metric": "ticks_overrun (tick work > 16.7 ms)",
            "value": rt["ticks_overrun"],
            "goal": "0",
        },
    ]
    emit("assist", rows, summary, json_out)
