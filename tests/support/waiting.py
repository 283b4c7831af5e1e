"""Waiting on an observed state (never a fixed sleep): the suite runs on loaded machines."""

from __future__ import annotations

import time
from typing import Any


def wait_until(check: Any, timeout: float = 30.0, what: str = "") -> Any:
    """Poll `check()` until it returns something true; return it (AssertionError at timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (v := check()) is not None and v is not False:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out: {what}")
