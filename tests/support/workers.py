"""The participant worker processes of a test's server (Linux /proc)."""

from __future__ import annotations

from pathlib import Path

from server.bench.harness import LiveServer


def worker_pids(server: LiveServer) -> list[int]:
    """The server's participant workers (multiprocessing spawn children; zombies excluded)."""
    assert server.proc is not None
    pids = set()
    for task in Path(f"/proc/{server.proc.pid}/task").iterdir():
        try:
            children = (task / "children").read_text().split()
        except OSError:
            continue
        for pid in children:
            try:
                if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    pids.add(int(pid))
            except OSError:
                pass
    return sorted(pids)
