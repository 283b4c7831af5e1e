"""Helpers of the browser tests."""

from __future__ import annotations

from playwright.sync_api import Page

from tests.support.waiting import wait_until as _wait_until


def wait_until(page: Page, expression: str, timeout: float = 30_000) -> None:
    """`page.wait_for_function(expression)` for our pages: Playwright's polling evaluates the
    string with `eval` in the page, which their Content-Security-Policy (script-src 'self')
    refuses; `page.evaluate` runs through DevTools, outside the policy. `timeout` in ms. Polls
    every 100 ms through the tests' one wait helper, Playwright handling the page's events
    meanwhile."""
    _wait_until(
        lambda: page.evaluate(expression),
        timeout / 1000,
        f"not true within {timeout / 1000:.0f} s: {expression}",
        interval=0.1,
        sleep=lambda s: page.wait_for_timeout(s * 1000),
    )
