"""Keeping a trial's ticks on time: how the process and the tick thread are set up, and the
warm-up before the trial's clock starts. Each exists because a measured late tick had that
cause (docs/performance.md, "Late ticks", "A short GIL switch interval while trials run" and
"How the hot paths are built"; `server/study/tick_causes.py` tells the causes apart):

- `SWITCH_INTERVAL_S`: another thread holding the GIL (the viser server, the sample writer)
  hands it back to the tick thread sooner.
- `lock_memory`: the kernel pages out library code a tick has not run for a while, and the
  next tick that runs it waits for the disk. The app's process locks its memory too
  (server/app.py: it relays every control and view frame).
- `realtime_tick_thread` / `normal_thread`: on a busy machine a woken tick thread waits for a
  CPU behind other processes' time slices.
- `warm_up`: a fresh process's first calls compile or load code, and a full garbage collection
  would land in a tick.

The trial runner (`server/study/runner.py`) uses all of them; `psnlab bench assist`
(`server/bench/assist.py`) runs its ticks the same way."""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import resource
from typing import Any

import numpy as np

from server.sim.simulation import StepInfo
from server.study.tick_protocols import TickPolicy, TickSim

log = logging.getLogger(__name__)

# The interpreter's thread switch interval while trials run (Python's default is 5 ms): when
# another thread (the viser server, the sample writer) holds the GIL it hands it back to the
# tick thread sooner. Measured on the 3-minute parking bench with the NMPC still in a thread,
# 7 missed ticks became 1 and the worst lateness 35 -> 12 ms.
SWITCH_INTERVAL_S = 0.0005

_MCL_ALL_ON_FAULT = 1 | 2 | 4  # MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT (Linux >= 4.4)
_memory_locked: bool | None = None


def lock_memory() -> bool:
    """Keep this process's pages in RAM once touched (mlockall with MCL_ONFAULT: no page is
    faulted in early, so resident memory does not grow). The kernel otherwise pages out library
    code that a tick has not run for a while (here DAMON's `pageout` scheme does so
    continuously), and the next tick that runs it waits for the disk: measured on the parking
    bench, 100 major page faults a minute and ticks up to 66 ms late with an idle machine.
    Only as root or with an unlimited RLIMIT_MEMLOCK: under a finite limit MCL_FUTURE would
    make later allocations fail. Otherwise it says so once and the trial runs as before."""
    global _memory_locked
    if _memory_locked is None:
        _memory_locked = False
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
            log.info("memory not locked (RLIMIT_MEMLOCK is finite): ticks may wait for page faults")
            return False
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(_MCL_ALL_ON_FAULT) == 0:
                _memory_locked = True
            else:
                log.info(
                    "memory not locked (mlockall: %s): ticks may wait for page faults",
                    os.strerror(ctypes.get_errno()),
                )
        except (OSError, AttributeError):
            log.info("memory not locked: no mlockall on this platform")
    return _memory_locked


# SCHED_FIFO priority of the tick thread: above every normal (CFS) thread, below the kernel's
# own real-time threads (priority 50, e.g. interrupt threads) so that they still run first.
TICK_RT_PRIORITY = 10
_rt_refused = False  # said once


def realtime_tick_thread() -> bool:
    """Run the calling thread (the tick's) under SCHED_FIFO, where the OS lets it.

    A tick sleeps until its slot; on a busy machine the normal scheduler then leaves the woken
    thread waiting for a CPU behind other processes' time slices: on `psnlab bench assist`
    at load ~7 on 2 cores, 97 ticks of 2,400 were late that way (runnable 20-170 ms before the
    tick ran; tick work under 1 ms) and their backlog made 365 more late
    (server/study/tick_causes.py tells which). A real-time thread runs as soon as it wakes.
    It cannot starve the machine: a tick works a few ms in 16.7, the kernel caps real-time
    threads at 95 % of each second, and SCHED_RESET_ON_FORK keeps it from any child process
    (the NMPC solver stays a normal process at nice 5). Needs root or RLIMIT_RTPRIO;
    PSNLAB_TICK_REALTIME=0 turns it off. False (said once) where it is not possible."""
    global _rt_refused
    if os.environ.get("PSNLAB_TICK_REALTIME", "1") == "0" or not hasattr(os, "SCHED_FIFO"):
        return False
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(TICK_RT_PRIORITY))
        return True
    except OSError as exc:
        if not _rt_refused:
            _rt_refused = True
            log.info("tick thread not real-time (%s): ticks may wait for a CPU", exc)
        return False


def normal_thread() -> None:
    """Back to the normal scheduler (the calling thread), after `realtime_tick_thread`: the end
    of a trial (its metrics, its callback) is not a tick."""
    if hasattr(os, "SCHED_OTHER"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def warm_up(
    sim: TickSim, policy: TickPolicy, seed: int | None, options: dict[str, Any] | None
) -> StepInfo:
    """Reset the trial after one untimed, unrecorded tick, and return the reset's StepInfo.

    In a fresh process numba loads its cached machine code on a function's first call and torch
    builds its kernels (0.2 to 0.3 s measured), which would otherwise be the first tick the
    participant drives. Then what is alive is frozen out of the garbage collector's reach, so
    that a full collection (about 30 ms with torch, casadi and pybullet loaded) never lands in a
    tick; the caller runs `gc.unfreeze()` when the trial ends."""
    sim.reset(seed=seed, options=options)
    policy.reset(sim)
    sim.step(policy.act(sim, np.zeros(3)).applied)
    info = sim.reset(seed=seed, options=options)
    policy.reset(sim)
    gc.collect()
    gc.freeze()
    return info
