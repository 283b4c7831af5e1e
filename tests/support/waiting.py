"""Waiting on an observed state (never a fixed sleep): the suite runs on loaded machines. The one
polling loop of the tests; the browser tests' `wait_until(page, expression)`
(tests/browser/support.py) polls through it too."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(
    check: Callable[[], T | None],
    timeout: float = 30.0,
    what: str = "",
    *,
    interval: float = 0.05,
    sleep: Callable[[float], object] = time.sleep,
) -> T:
    """Call `check()` every `interval` seconds until it returns something true, and return that
    (AssertionError after `timeout` seconds). `sleep(seconds)` waits between calls: a browser
    test passes one that lets Playwright handle the page's events meanwhile."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if v := check():
            return v
        sleep(interval)
    raise AssertionError(f"timed out: {what}" if what else f"timed out after {timeout:g} s")
