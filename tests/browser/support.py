"""Helpers of the browser tests."""

from __future__ import annotations

import time

from playwright.sync_api import Page


def wait_until(page: Page, expression: str, timeout: float = 30_000) -> None:
    """`page.wait_for_function(expression)` for our pages: Playwright's polling evaluates the
    string with `eval` in the page, which their Content-Security-Policy (script-src 'self')
    refuses; `page.evaluate` runs through DevTools, outside the policy. `timeout` in ms."""
    deadline = time.monotonic() + timeout / 1000
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise AssertionError(f"not true within {timeout / 1000:.0f} s: {expression}")
        page.wait_for_timeout(100)
