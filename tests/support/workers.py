"""The participant worker processes of a test's server (Linux /proc)."""

from __future__ import annotations

from server.bench import procs
from server.testing.harness import LiveServer


def worker_pids(server: LiveServer) -> list[int]:
    """The server's participant workers (children of its fork server, or its own spawned
    children), alive."""
    assert server.proc is not None
    return sorted(procs.workers(server.proc.pid))
