"""A scripted participant for tests: the participant HTTP API and the control WebSocket, driven
as a browser would (full throttle, no steering unless told)."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import httpx
import websockets


class Scripted:
    def __init__(self, base: str, code: str) -> None:
        self.base, self.code = base, code
        self.http = httpx.Client(base_url=base, timeout=30)
        self.last_status: dict[str, Any] = {}
        self.messages: list[dict[str, Any]] = []

    def state(self) -> dict[str, Any]:
        return self.http.get(f"/api/p/{self.code}").raise_for_status().json()

    def step(self, step: str, payload: dict[str, Any] | None = None) -> dict[str, Any]:
        r = self.http.post(f"/api/p/{self.code}/steps/{step}", json={"payload": payload or {}})
        return r.raise_for_status().json()

    def to_first_trial(self) -> dict[str, Any]:
        self.step("consent", {"agree": True})
        self.step("instructions")
        return self.step("controls", {"device": "script"})

    def start_trial(self) -> dict[str, Any]:
        return self.http.post(f"/api/p/{self.code}/trial", json={}).raise_for_status().json()

    async def drive(
        self,
        seconds: float,
        steer: float = 0.0,
        throttle: float = 1.0,
        until_end: bool = False,
        start: bool = True,
        hz: float = 60.0,
    ) -> None:
        """Open the control socket, start the trial, send controls for `seconds` (or until the
        trial ends), recording status messages."""
        url = self.base.replace("http", "ws") + f"/ws/p/{self.code}"
        async with websockets.connect(url, close_timeout=0.5) as ws:
            if start:
                await asyncio.to_thread(self.start_trial)
            loop = asyncio.get_running_loop()
            t_end = loop.time() + seconds
            seq = 0
            while loop.time() < t_end:
                await ws.send(
                    json.dumps(
                        {
                            "type": "control",
                            "seq": seq,
                            "t": 0,
                            "steer": steer,
                            "throttle": throttle,
                            "brake": 0.0,
                        }
                    )
                )
                seq += 1
                try:
                    while True:
                        m = json.loads(await asyncio.wait_for(ws.recv(), 1 / hz))
                        self.messages.append(m)
                        if m["type"] == "status":
                            self.last_status = m
                        if m["type"] == "trial_end" and until_end:
                            return
                except TimeoutError:
                    pass
