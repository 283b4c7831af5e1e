"""Kept for imports: the server harness lives in server/testing/harness.py."""

from server.testing.harness import LiveServer, psnlab

__all__ = ["LiveServer", "psnlab"]
