"""A participant page as the server sees it, for fault tests: the control WebSocket with
controls at 60 Hz and (optionally) the page's heartbeat at 4 Hz, each switchable, and every
message from the server kept, with a way to wait for one."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import websockets


class PageClient:
    def __init__(self, base: str, code: str, view: bool = False) -> None:
        self.url = base.replace("http", "ws", 1) + f"/ws/p/{code}" + ("?view=1" if view else "")
        self.controls = True  # send controls (full throttle by default)
        self.control = (0.0, 1.0, 0.0)
        self.heartbeats = False  # send the page's heartbeat
        self.visible, self.view_ok = True, False
        self.messages: list[tuple[float, dict[str, Any]]] = []  # (monotonic time, message)
        self.last_heartbeat = 0.0
        self._new = asyncio.Event()
        self._ws: Any = None

    @property
    def statuses(self) -> list[dict[str, Any]]:
        return [m for _, m in self.messages if m["type"] == "status"]

    @property
    def status(self) -> dict[str, Any]:
        s = self.statuses
        return s[-1] if s else {}

    async def wait_for(
        self, check: Callable[[dict[str, Any]], bool], timeout: float = 30.0, since: int = 0
    ) -> tuple[float, dict[str, Any]]:
        """The first message from index `since` on that passes `check`, with its arrival."""
        deadline = time.monotonic() + timeout
        i = since
        while True:
            while i < len(self.messages):
                at, m = self.messages[i]
                i += 1
                if check(m):
                    return at, m
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(
                    f"no such message in {timeout} s; last: "
                    f"{self.messages[-1][1] if self.messages else None}"
                )
            self._new.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new.wait(), left)

    async def heartbeat(self) -> None:
        await self._ws.send(
            json.dumps(
                {
                    "type": "heartbeat",
                    "visible": self.visible,
                    "focused": True,
                    "view": self.view_ok,
                }
            )
        )
        self.last_heartbeat = time.monotonic()

    async def send(self, message: dict[str, Any]) -> None:
        await self._ws.send(json.dumps(message))

    @contextlib.asynccontextmanager
    async def open(self) -> AsyncIterator[PageClient]:
        async with websockets.connect(self.url, close_timeout=0.5) as ws:
            self._ws = ws
            tasks = [asyncio.create_task(self._read()), asyncio.create_task(self._send_loop())]
            try:
                yield self
            finally:
                for t in tasks:
                    t.cancel()

    async def _read(self) -> None:
        async for raw in self._ws:
            self.messages.append((time.monotonic(), json.loads(raw)))
            self._new.set()

    async def _send_loop(self) -> None:
        seq, k = 0, 0
        while True:
            if self.controls:
                steer, throttle, brake = self.control
                await self.send(
                    {
                        "type": "control",
                        "seq": seq,
                        "t": 0,
                        "steer": steer,
                        "throttle": throttle,
                        "brake": brake,
                    }
                )
                seq += 1
            if self.heartbeats and k % 15 == 0:
                await self.heartbeat()
            k += 1
            await asyncio.sleep(1 / 60)
