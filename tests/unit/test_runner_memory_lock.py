"""The trial runner keeps its pages in RAM (see `server.study.tick_tuning.lock_memory`)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys

import pytest

from server.study import tick_tuning

CHILD = """
import re
from server.study.tick_tuning import lock_memory
locked = lock_memory()
block = bytearray(32 * 1024 * 1024)  # touched: with MCL_ONFAULT its pages are locked now
for i in range(0, len(block), 4096):
    block[i] = 1
status = open("/proc/self/status").read()
print(locked, int(re.search(r"VmLck:\\s+(\\d+) kB", status).group(1)))
"""


def test_touched_memory_is_locked_where_it_may_be() -> None:
    out = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, check=True, timeout=60
    ).stdout.split()
    may = (
        os.geteuid() == 0
        or resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == resource.RLIM_INFINITY
    )
    if may:
        assert out[0] == "True"
        assert int(out[1]) >= 32 * 1024  # kB: the touched block at least
    else:
        assert out == ["False", "0"]


def test_under_a_finite_limit_memory_is_not_locked(monkeypatch: pytest.MonkeyPatch) -> None:
    """MCL_FUTURE under a finite RLIMIT_MEMLOCK would make later allocations fail: skip it."""
    monkeypatch.setattr(tick_tuning, "_memory_locked", None)
    monkeypatch.setattr(tick_tuning.os, "geteuid", lambda: 1000)
    monkeypatch.setattr(tick_tuning.resource, "getrlimit", lambda _: (8 << 20, 8 << 20))
    called = []
    monkeypatch.setattr(tick_tuning.ctypes, "CDLL", lambda *a, **k: called.append(a))
    assert tick_tuning.lock_memory() is False
    assert called == []
