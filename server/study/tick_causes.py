"""Why a tick was late: cheap per-tick measurements and the likely cause of each late tick.

A `TickProbe` is told when a tick's slot began, when the tick itself began, where each of its
phases ended (policy, sim step, scene, ...), and the tick's deadline. On every tick it reads the
thread's CPU clock at each phase end, `getrusage(RUSAGE_THREAD)` at the start, and the thread's
scheduler statistics (`/proc/thread-self/schedstat`: time on a CPU and time runnable but waiting
for one) at the start and the end, and the machine's steal time at the start: about 25
microseconds a tick. It keeps the garbage
collector's running time from `gc.callbacks`. A tick that finishes after its deadline gets a
record of what was measured and a cause: the component that took the most of its slot.

- `backlog`: the tick began late because the previous tick ended after this one's slot began
  (`after` names the late tick that started the run: its cause is the root);
- `wakeup`: the thread slept until its slot and was woken late (`wakeup_runq_ms`: the part of
  it spent runnable, waiting for a CPU; the rest is a timer that fired late: the kernel or the
  hypervisor);
- `gc`: Python's garbage collector ran inside the tick (in its thread, or in another thread
  while the tick waited for the GIL);
- `preempted`: during the tick, runnable but waiting for a CPU (another process had it);
- `steal`: off the CPU, not waiting for a CPU, while the hypervisor ran something else on the
  machine's virtual CPUs (/proc/stat's steal time, all CPUs, 10 ms units: a bound);
- `page_fault`: off the CPU, not waiting for a CPU, with major page faults (the disk);
- `blocked`: off the CPU, not waiting for a CPU, without major faults (a lock, the GIL held by
  another thread, I/O);
- `solver`: CPU time in calls wrapped with `TickProbe.wrap` (the NMPC process's socket I/O);
- one cause per phase name (`policy`, `sim`, `scene`, ...): the phase's own CPU time, minus the
  collector's time and wrapped calls inside it.

The components do not overlap: they sum to the time from the slot's start to the tick's end.
Minor page faults are on-CPU and show in the phase that took them; their count is recorded.
Where /proc has no schedstat, off-CPU time with involuntary context switches counts as
`preempted`."""

from __future__ import annotations

import gc
import os
import resource
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

MAX_KEPT = 2000  # late-tick records kept (counts go on beyond this)

_RUSAGE = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)


class ProcFile:
    """One /proc file read again and again: a descriptor opened once, each read a single pread
    (a few microseconds, no allocation of a file object); without /proc or the file, every
    read is None."""

    def __init__(self, path: str) -> None:
        try:
            self.fd: int | None = os.open(path, os.O_RDONLY)
        except OSError:
            self.fd = None

    def fields(self, size: int = 256) -> list[bytes] | None:
        """The file's whitespace-separated fields now (its first `size` bytes)."""
        if self.fd is None:
            return None
        try:
            return os.pread(self.fd, size, 0).split()
        except OSError:
            return None

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def schedstat_seconds(f: ProcFile) -> tuple[float, float] | None:
    """(time on a CPU, time runnable waiting for one) in seconds from a schedstat file (ns)."""
    fields = f.fields(128)
    try:
        return (int(fields[0]) * 1e-9, int(fields[1]) * 1e-9) if fields else None
    except (ValueError, IndexError):
        return None


class _SchedStat(ProcFile):
    """The calling thread's (time on a CPU, time runnable waiting for one) in seconds, from
    /proc/thread-self/schedstat (opened in that thread)."""

    def __init__(self) -> None:
        super().__init__("/proc/thread-self/schedstat")

    def __call__(self) -> tuple[float, float] | None:
        return schedstat_seconds(self)


class Steal(ProcFile):
    """The machine's steal time so far (the hypervisor running something else on our virtual
    CPUs), in seconds: /proc/stat's first line, all CPUs summed, in 10 ms units (USER_HZ)."""

    def __init__(self) -> None:
        self.hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        super().__init__("/proc/stat")

    def __call__(self) -> float:
        fields = self.fields(256)
        try:
            return int(fields[8]) / self.hz if fields else 0.0
        except (ValueError, IndexError):
            return 0.0


class TickProbe:
    """Measure each tick; `late` lists the late ticks, `causes` counts them by cause."""

    def __init__(self, phases: tuple[str, ...], clock: Callable[[], float] = time.perf_counter):
        self.phases = phases
        self.clock = clock
        self.late: list[dict[str, Any]] = []
        self.causes: Counter[str] = Counter()
        self.ticks = 0
        self.gc_collections = 0
        self._gc_s = 0.0  # CPU time of the tick thread's own collections so far
        self._gc_other_s = 0.0  # wall time of other threads' collections (they hold the GIL)
        self._gc_other0 = 0.0
        self._gc_t0 = 0.0
        self._gc_gen = -1  # the oldest generation collected since the tick began
        self._thread = threading.get_ident()  # the tick's thread, set again by begin()
        self._sched: _SchedStat | None = None
        self._sched_thread = 0
        self._sub_cpu = 0.0  # CPU time in wrapped calls so far
        self._sub_gc = 0.0  # collector time inside wrapped calls so far
        self._sub_calls = 0
        self._calls0 = 0
        self._marks: list[tuple[float, float, float, float, float]] = []  # wall cpu gc sub subgc
        self._slot = 0.0
        self._ru0: Any = None
        self._ss0: tuple[float, float] | None = None  # schedstat at the tick's start
        self._steal = Steal()
        self._steal0 = 0.0
        self._prev_end: float | None = None  # the previous tick's end
        self._prev_ss: tuple[float, float] | None = None  # schedstat at the previous tick's end
        self._run_root: int | None = None  # the first late tick of the current run of late ones
        gc.callbacks.append(self._on_gc)
        self._installed = True

    # -- the collector ------------------------------------------------------------------------
    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        # A collection runs in the thread whose allocation triggered it, holding the GIL: in the
        # tick's thread it is on-CPU time of the tick (measured on the thread's CPU clock); in
        # another thread it is time the tick may wait for the GIL (measured in wall time).
        own = threading.get_ident() == self._thread
        if phase == "start":
            self._gc_t0 = time.thread_time() if own else time.perf_counter()
            return
        if own:
            self._gc_s += time.thread_time() - self._gc_t0
        else:
            self._gc_other_s += time.perf_counter() - self._gc_t0
        self.gc_collections += 1
        self._gc_gen = max(self._gc_gen, int(info.get("generation", 0)))

    def close(self) -> None:
        if self._installed:
            gc.callbacks.remove(self._on_gc)
            self._installed = False
        if self._sched is not None:
            self._sched.close()
        self._steal.close()

    # -- wrapped calls (time blocked on another process) --------------------------------------
    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """`fn` timed as the `solver` component of the tick that calls it."""

        def timed(*args: Any, **kwargs: Any) -> Any:
            c0, g0 = time.thread_time(), self._gc_s
            try:
                return fn(*args, **kwargs)
            finally:
                self._sub_cpu += time.thread_time() - c0
                self._sub_gc += self._gc_s - g0
                self._sub_calls += 1

        return timed

    # -- one tick -----------------------------------------------------------------------------
    def begin(self, slot_start: float, now: float | None = None) -> None:
        """The tick begins (`now`, on `clock`); its slot began at `slot_start`."""
        ident = threading.get_ident()
        if self._sched is None or self._sched_thread != ident:
            if self._sched is not None:
                self._sched.close()
            self._sched, self._sched_thread = _SchedStat(), ident
            self._prev_ss = None
        self._thread = ident
        self._slot = slot_start
        self._gc_gen = -1
        self._gc_other0 = self._gc_other_s
        self._ss0 = self._sched()
        self._steal0 = self._steal()
        self._ru0 = resource.getrusage(_RUSAGE)
        t = self.clock() if now is None else now
        self._marks = [(t, time.thread_time(), self._gc_s, self._sub_cpu, self._sub_gc)]
        self._calls0 = self._sub_calls

    def mark(self) -> float:
        """The current phase ends (phases in the order given to the constructor); returns the
        time (on `clock`): after the last phase, the tick's end."""
        t = self.clock()
        self._marks.append((t, time.thread_time(), self._gc_s, self._sub_cpu, self._sub_gc))
        return t

    def end(self, index: int, deadline: float, **context: Any) -> dict[str, Any] | None:
        """The tick ended at its last mark: a record with its cause if that is after
        `deadline`, else None. `context` (e.g. the solver's state) goes into the record."""
        self.ticks += 1
        end_wall = self._marks[-1][0]
        assert self._sched is not None
        ss = self._sched()
        rec = None
        if end_wall > deadline:
            rec = self._attribute(index, deadline, ss, resource.getrusage(_RUSAGE), context)
            self.causes[rec["cause"]] += 1
            if len(self.late) < MAX_KEPT:
                self.late.append(rec)
        else:
            self._run_root = None
        self._prev_end, self._prev_ss = end_wall, ss
        return rec

    def _attribute(
        self,
        index: int,
        deadline: float,
        ss: tuple[float, float] | None,
        ru: Any,
        context: dict[str, Any],
    ) -> dict[str, Any]:
        m, ru0, ss0 = self._marks, self._ru0, self._ss0
        start_wall = m[0][0]
        # before the tick: the previous tick's overrun into this slot, then the wake-up
        prev_end = self._prev_end if self._prev_end is not None else self._slot
        backlog = max(min(prev_end, start_wall) - self._slot, 0.0)
        wakeup = max(start_wall - max(self._slot, prev_end), 0.0)
        wake_runq = None
        if ss0 is not None and self._prev_ss is not None:
            wake_runq = ss0[1] - self._prev_ss[1]
        comp: dict[str, float] = {"backlog": backlog, "wakeup": wakeup}
        off_cpu = gc_total = solver = 0.0
        for name, a, b in zip(self.phases, m, m[1:], strict=False):
            wall, cpu, gcs = b[0] - a[0], b[1] - a[1], b[2] - a[2]
            sub = (b[3] - a[3]) - (b[4] - a[4])  # wrapped calls' CPU, their collections aside
            off_cpu += max(wall - cpu, 0.0)
            gc_total += gcs
            solver += sub
            comp[name] = max(cpu - gcs - sub, 0.0)
        comp["solver"] = max(solver, 0.0)
        # off the CPU while another thread collected: that thread held the GIL, for the collector
        gc_other = min(self._gc_other_s - self._gc_other0, off_cpu)
        comp["gc"] = gc_total + gc_other
        off = off_cpu - gc_other
        majflt = ru.ru_majflt - ru0.ru_majflt
        nivcsw = ru.ru_nivcsw - ru0.ru_nivcsw
        if ss is not None and ss0 is not None:
            runq = min(max(ss[1] - ss0[1], 0.0), off)
        else:  # no schedstat: an involuntary switch is the sign of a preemption
            runq = off if nivcsw > 0 else 0.0
        comp["preempted"] = runq
        # Off the CPU, not runnable in this kernel's eyes, while the hypervisor stole time: the
        # thread's virtual CPU was not running. Steal is counted for all CPUs in 10 ms units, so
        # this is an upper bound, never more than the time it explains.
        steal = min(max(self._steal() - self._steal0, 0.0), off - runq)
        comp["steal"] = steal
        comp["page_fault" if majflt > 0 else "blocked"] = off - runq - steal
        cause = max(comp, key=lambda k: comp[k])
        if cause == "backlog" and self._run_root is not None:
            after = self._run_root
        else:
            after, self._run_root = None, index
        return {
            "tick": index,
            "late_ms": round((m[-1][0] - deadline) * 1e3, 3),
            "cause": cause,
            "after": after,
            "work_ms": round((m[-1][0] - start_wall) * 1e3, 3),
            **{f"{k}_ms": round(v * 1e3, 3) for k, v in comp.items()},
            "wakeup_runq_ms": None if wake_runq is None else round(wake_runq * 1e3, 3),
            "off_cpu_ms": round(off_cpu * 1e3, 3),
            "gc_other_thread_ms": round(gc_other * 1e3, 3),
            "gc_generation": self._gc_gen,
            "minflt": ru.ru_minflt - ru0.ru_minflt,
            "majflt": majflt,
            "nivcsw": nivcsw,
            "nvcsw": ru.ru_nvcsw - ru0.ru_nvcsw,
            "solver_calls": self._sub_calls - self._calls0,
            **context,
        }
