"""Browser fixtures: Debian's chromium driven by Playwright, and a real server process."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, sync_playwright

from server.testing.harness import CHROMIUM_ARGS, LiveServer, launch_chromium

__all__ = ["CHROMIUM_ARGS"]


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    # Module scope: Playwright's sync API keeps an event loop running while it is open, and
    # tests elsewhere call asyncio.run().
    with sync_playwright() as pw:
        b = launch_chromium(pw)
        yield b
        b.close()


@pytest.fixture(autouse=True)
def _close_pages(request: pytest.FixtureRequest) -> Iterator[None]:
    """The pages a test opened close when it ends, passed or failed: a page left open
    (rendering in software WebGL, polling a stopped server) would load the machine for the
    tests after it. Pages of contexts that outlive the test (module fixtures) are closed; the
    contexts themselves stay."""
    if "browser" not in request.fixturenames:
        yield
        return
    browser = request.getfixturevalue("browser")
    before = {id(p) for c in browser.contexts for p in c.pages}
    contexts_before = {id(c) for c in browser.contexts}
    yield
    for context in list(browser.contexts):
        if id(context) not in contexts_before:
            context.close()
            continue
        for page in list(context.pages):
            if id(page) not in before:
                page.close()


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    url = f"sqlite:///{tmp_path / 'psnlab.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    server.db_url = url  # type: ignore[attr-defined]
    yield server
    server.stop()
