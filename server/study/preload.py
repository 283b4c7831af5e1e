"""Loaded once by the participant workers' fork server (`server.study.host`), before it forks
any worker: the modules a worker runs and the machine code numba loads on a kernel's first call
(a simulation of each task is built, stepped and rolled out once) and the racing circuit's
pybullet world, kept (`server.sim.world.keep`) for a racing worker to take instead of building
its own. A forked worker starts with all of it in pages it shares with the fork server
and every other worker, instead of loading its own copy; `gc.freeze()` keeps the collector from
writing into those pages (which would copy them into each worker), and `malloc_trim` hands back
what the warm-up freed (every worker would count it in its resident memory). Figures:
docs/performance.md ("Worker memory")."""

from __future__ import annotations

import gc
import sys

import numpy as np

import server.assist.policy
import server.storage.samples
import server.stream.scene
import server.stream.viser_host
import server.study.host
from server.sim import make_task
from server.sim.simulation import Simulation
from server.sim.world import keep
from server.study import heap

# the worker's own module and what it imports, its view and its policies
LOADED = (
    server.study.host,
    server.stream.scene,
    server.stream.viser_host,
    server.assist.policy,
    server.storage.samples,
)


# numba checks for a BLAS on its first kernel by importing scipy.linalg: ~15 MB of resident
# memory in the fork server, and so in every worker's. No kernel of ours calls BLAS (np.dot, @,
# np.linalg inside @njit), so the fork server tells numba there is none: a module set to None
# in sys.modules cannot be imported (numba then leaves out its BLAS functions; a kernel that
# used one would fail to compile, with numba's "scipy 0.16+ is required" error).
sys.modules.setdefault("scipy.linalg.cython_blas", None)  # type: ignore[arg-type]


def _warm() -> None:
    for task in ("racing", "parking"):
        sim = Simulation(make_task(task))
        sim.rollout_open_loop(np.zeros((5, 60, 3)))
        sim.step(np.zeros(3))
        if task == "racing":  # PSN's expert and rollout kernels (parking's solver is a
            # process of its own, started by the trial)
            policy = server.assist.policy.make_policy("psn", sim.task, None)
            policy.reset(sim)
            for _ in range(3):
                sim.step(policy.act(sim, np.array([0.0, 1.0, 0.0])).applied)
        if task == "racing":
            keep(sim.world)  # racing's world is the large one (3,200 barrier boxes)
        else:  # kept too, parking's DIRECT client (~28 MB) would sit in every racing worker's
            sim.close()  # resident pages, and closing it there hands only part of it back


_warm()
gc.collect()
heap.trim()
gc.freeze()
