"""A server's process tree from Linux /proc, for the benchmarks and the tests: its
descendants, which of them are participants' workers, their CPU time and memory."""

from __future__ import annotations

import os

from server.study.worker import WORKER_NAME


def descendants(pid: int) -> list[int]:
    """All descendants of `pid` (the fork server's workers are grandchildren of the app)."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _stat(pid: int) -> list[str]:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def is_worker(pid: int) -> bool:
    """A participant's worker (named by `server.study.worker`), alive: not the fork server,
    the resource tracker or a zombie."""
    try:
        with open(f"/proc/{pid}/comm", "rb") as f:
            return f.read().strip() == WORKER_NAME and _stat(pid)[0] != "Z"
    except (OSError, IndexError):
        return False


def workers(pid: int) -> list[int]:
    return [p for p in descendants(pid) if is_worker(p)]


def cpu_ticks(pid: int) -> int:
    """utime + stime of one process, in clock ticks."""
    try:
        fields = _stat(pid)
        return int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return 0


def cpu_seconds(pid: int, tree: bool = True) -> float:
    """CPU seconds of a process (and, with `tree`, of all its descendants alive now)."""
    procs = [pid, *descendants(pid)] if tree else [pid]
    return sum(cpu_ticks(p) for p in procs) / os.sysconf("SC_CLK_TCK")


def start_time(pid: int) -> int:
    try:
        return int(_stat(pid)[19])
    except (OSError, IndexError, ValueError):
        return 1 << 62


def memory_mb(pid: int) -> dict[str, float]:
    """rss (resident, shared pages counted in full), pss (shared pages divided among the
    processes sharing them: what this process costs) and uss (its pages alone), in MB."""
    out = {"rss": 0.0, "pss": 0.0, "uss": 0.0}
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                key, _, rest = line.partition(":")
                kb = rest.split()[0] if rest.split() else "0"
                if key == "Rss":
                    out["rss"] = int(kb) / 1024
                elif key == "Pss":
                    out["pss"] = int(kb) / 1024
                elif key in ("Private_Clean", "Private_Dirty"):
                    out["uss"] += int(kb) / 1024
    except (OSError, ValueError):
        pass
    return out
