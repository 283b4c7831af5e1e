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
    """A test's pages close when it ends, passed or failed: a page left open (rendering in
    software WebGL, polling a stopped server) would load the machine for the tests after it."""
    yield
    if "browser" in request.fixturenames:
        for context in list(request.getfixturevalue("browser").contexts):
            context.close()


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    url = f"sqlite:///{tmp_path / 'psnlab.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    server.db_url = url  # type: ignore[attr-defined]
    yield server
    server.stop()
