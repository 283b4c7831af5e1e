"""Late ticks get their cause (server/study/tick_causes.py, `psnlab bench assist`).

Each fault is planted inside a tick from a known state (a collection called, a wrapped call
that works, a file's pages dropped from the page cache) and the tick is made late by its
deadline (the tick's own start), never by sleeping. Nothing here asserts a wall-clock time: on
a loaded machine the planted tick may also wait for a CPU, so a test asserts what the fault
must produce whatever the load (its component beats the other on-CPU components) and that the
cause is the largest component."""

from __future__ import annotations

import gc
import mmap
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server.study.tick_causes import ProcFile, TickProbe, schedstat_seconds

CPU_COMPONENTS = ("backlog", "wakeup", "policy", "sim", "solver")
OFF_CPU = ("preempted", "steal", "blocked", "page_fault")


@pytest.fixture
def probe() -> Iterator[TickProbe]:
    p = TickProbe(("policy", "sim"))
    yield p
    p.close()


def components(rec: dict[str, Any]) -> dict[str, float]:
    return {k: rec[f"{k}_ms"] for k in (*CPU_COMPONENTS, "gc", *OFF_CPU) if f"{k}_ms" in rec}


def assert_cause_is_largest(rec: dict[str, Any]) -> None:
    comp = components(rec)
    assert comp[rec["cause"]] == max(comp.values()), rec


def late_tick(probe: TickProbe, fault: Any, index: int = 0) -> dict[str, Any]:
    """One tick whose policy phase runs `fault`, judged against its own start (so it is late
    by construction: it ends after it began)."""
    t0 = time.perf_counter()
    probe.begin(t0, t0)
    fault()
    probe.mark()
    probe.mark()
    rec = probe.end(index, deadline=t0)
    assert rec is not None
    return rec


def test_a_tick_before_its_deadline_has_no_record(probe: TickProbe) -> None:
    t0 = time.perf_counter()
    probe.begin(t0, t0)
    probe.mark()
    probe.mark()
    assert probe.end(0, deadline=t0 + 3600.0) is None
    assert probe.ticks == 1 and probe.late == [] and not probe.causes


def test_a_collection_in_the_tick_is_gc(probe: TickProbe) -> None:
    was = gc.isenabled()
    gc.disable()  # no automatic collection before the planted one
    try:
        for _ in range(200_000):  # garbage that only the cycle collector frees
            a: list[Any] = []
            a.append(a)
        del a
        rec = late_tick(probe, gc.collect)
    finally:
        if was:
            gc.enable()
    assert rec["gc_generation"] == 2
    cpu = {k: rec[f"{k}_ms"] for k in CPU_COMPONENTS}
    assert rec["gc_ms"] > max(cpu.values()), rec  # not the policy's time: the collector's
    assert_cause_is_largest(rec)
    if rec["gc_ms"] >= max(rec.get(f"{k}_ms", 0.0) for k in OFF_CPU):
        assert rec["cause"] == "gc"
    assert probe.causes[rec["cause"]] == 1 and probe.late == [rec]


def test_time_in_the_solver_call_is_the_solver(probe: TickProbe) -> None:
    def solver_io() -> int:  # stands for receiving and unpickling a plan: CPU in the call
        return sum(i * i for i in range(1_000_000))

    wrapped = probe.wrap(solver_io)
    rec = late_tick(probe, wrapped)
    assert rec["solver_calls"] == 1
    cpu = {k: rec[f"{k}_ms"] for k in CPU_COMPONENTS if k != "solver"}
    assert rec["solver_ms"] > max(cpu.values()), rec  # the policy's phase without the call
    assert_cause_is_largest(rec)
    if rec["solver_ms"] >= max(rec["gc_ms"], *(rec.get(f"{k}_ms", 0.0) for k in OFF_CPU)):
        assert rec["cause"] == "solver"


def test_work_in_the_policy_is_the_policy(probe: TickProbe) -> None:
    rec = late_tick(probe, lambda: sum(i * i for i in range(1_000_000)))
    assert rec["policy_ms"] > max(rec["sim_ms"], rec["solver_ms"], rec["backlog_ms"]), rec
    assert rec["solver_calls"] == 0
    assert_cause_is_largest(rec)


def test_a_late_start_is_a_wakeup_and_the_ticks_after_it_a_backlog() -> None:
    """A synthetic clock: the slots and the tick's times are given, so this is exact."""
    times = iter([0.0501, 0.0502, 0.0503, 0.0504, 0.0505, 0.0506])
    probe = TickProbe(("policy", "sim"), clock=lambda: next(times))
    dt = 1 / 60
    try:
        probe.begin(0.0, 0.050)  # slot 0 began at 0: the thread woke 50 ms late
        probe.mark()
        probe.mark()
        first = probe.end(0, deadline=dt)
        probe.begin(dt, 0.0502)  # straight after it: behind because of tick 0
        probe.mark()
        probe.mark()
        second = probe.end(1, deadline=2 * dt)
        probe.begin(3 * dt, 0.0505)  # caught up: its slot began after the last end
        probe.mark()
        probe.mark()
        third = probe.end(2, deadline=4 * dt)
    finally:
        probe.close()
    assert first is not None and second is not None
    assert first["cause"] == "wakeup" and first["after"] is None
    assert first["wakeup_ms"] == pytest.approx(50.0)
    assert second["cause"] == "backlog" and second["after"] == 0
    assert second["backlog_ms"] == pytest.approx((0.0502 - dt) * 1e3, abs=1e-3)  # rounded
    assert third is None
    assert dict(probe.causes) == {"wakeup": 1, "backlog": 1}


def test_a_major_page_fault_is_a_page_fault(probe: TickProbe, tmp_path: Path) -> None:
    path = tmp_path / "cold"
    path.write_bytes(os.urandom(8 << 20))
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)  # out of the page cache: cold
        with mmap.mmap(fd, 0, access=mmap.ACCESS_READ) as m:
            m.madvise(mmap.MADV_RANDOM)  # no read-ahead: one fault per page touched

            def touch() -> int:
                return sum(m[i] for i in range(0, len(m), 64 << 10))

            rec = late_tick(probe, touch)
    finally:
        os.close(fd)
    if rec["majflt"] == 0:
        pytest.skip("the file's pages stayed cached (no major fault could be planted)")
    assert "blocked_ms" not in rec  # off the CPU with major faults: the disk, not a lock
    assert "page_fault_ms" in rec
    assert_cause_is_largest(rec)


def test_the_bench_reports_a_cause_for_every_missed_tick(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A short real-time parking run (NMPC process included): the late ticks it lists, and
    their counts by cause, are exactly the ticks it counts as missed (whatever that is here)."""
    from server.bench import assist
    from server.study import tick_tuning

    monkeypatch.setattr(tick_tuning, "lock_memory", lambda: False)  # not in the test process
    monkeypatch.setenv("PSNLAB_TICK_REALTIME", "0")  # nor a real-time pytest thread
    rt = assist._parking_realtime(2.0)
    assert rt["ticks"] == 120
    assert len(rt["late_ticks"]) == rt["ticks_missed"]
    assert sum(rt["late_causes"].values()) == rt["ticks_missed"]
    assert sum(rt["late_root_causes"].values()) == rt["ticks_missed"]
    for rec in rt["late_ticks"]:
        assert rec["late_ms"] > 0
        assert_cause_is_largest(rec)


def test_the_tick_thread_is_real_time_where_allowed_and_its_children_are_not(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import subprocess
    import sys
    import threading

    from server.study import tick_tuning

    seen: dict[str, Any] = {}

    def tick_thread() -> None:
        seen["rt"] = tick_tuning.realtime_tick_thread()
        seen["policy"] = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        child = [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"]
        seen["child"] = int(subprocess.run(child, capture_output=True, check=True).stdout)
        tick_tuning.normal_thread()
        seen["after"] = os.sched_getscheduler(0)

    t = threading.Thread(target=tick_thread)
    t.start()
    t.join()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only that thread was changed
    if seen["rt"]:
        assert seen["policy"] == os.SCHED_FIFO
    else:  # not permitted here (no root, no RLIMIT_RTPRIO): the thread stays as it was
        assert seen["policy"] == os.SCHED_OTHER
    assert seen["child"] == os.SCHED_OTHER  # the NMPC solver, spawned by a tick, is normal
    assert seen["after"] == os.SCHED_OTHER
    monkeypatch.setenv("PSNLAB_TICK_REALTIME", "0")
    assert tick_tuning.realtime_tick_thread() is False


def test_a_backlog_counts_under_the_cause_that_started_it() -> None:
    from server.bench.assist import _root_causes

    late = [
        {"tick": 5, "cause": "wakeup", "after": None},
        {"tick": 6, "cause": "backlog", "after": 5},
        {"tick": 7, "cause": "backlog", "after": 5},
        {"tick": 20, "cause": "gc", "after": None},
        {"tick": 21, "cause": "backlog", "after": 20},
    ]
    assert _root_causes(late) == {"wakeup": 3, "gc": 2}


def test_a_proc_file_is_read_again_and_again_and_a_missing_one_reads_none() -> None:
    f = ProcFile("/proc/thread-self/schedstat")
    first = schedstat_seconds(f)
    sum(i * i for i in range(200_000))  # some CPU time on this thread
    second = schedstat_seconds(f)
    f.close()
    assert first is not None and second is not None and second[0] > first[0] > 0
    missing = ProcFile("/proc/no-such-file")
    assert missing.fields() is None and schedstat_seconds(missing) is None
