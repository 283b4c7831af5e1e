"""Kept for imports: the server harness lives in server/bench/harness.py."""

from server.bench.harness import LiveServer, psnlab

__all__ = ["LiveServer", "psnlab"]
