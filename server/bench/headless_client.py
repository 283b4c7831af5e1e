"""A participant page without a renderer: the same two WebSockets as the browser's page, in
Python, to time key -> pose without WebGL in the way (`psnlab bench e2e`).

- The view: viser 1.1.1's WebSocket through the app's proxy (`ws://<app>/view/{token}`, the
  subprotocol `viser-v1.1.1`, as viser's client derives it from the page's address). Like the
  browser's viser client it first reports a camera (`ViewerCameraMessage`, msgpack); it then
  receives frames in viser's wire format (`server.stream.proxy.frame_messages`: zstd-compressed
  msgpack of a message batch) and reads the car's pose from the hidden nodes the scene sends
  in every tick's batch: `/psn_pose` (x, y, yaw) and `/psn_tag` (seq of the newest applied
  control, tick, the server's time.time() at publication), both `SetPositionMessage`s. A
  frame's receipt is stamped as `recv()` returns it, before decoding.
- The controls: `ws://<app>/ws/p/{code}?view=1`, as web/static/js/control-worker.js speaks it:
  `{"type": "control", seq, t, steer, throttle, brake}` every 1/60 s while driving, one at once
  on every key change (the worker's own rule), and the heartbeat `{"type": "heartbeat",
  visible, focused, responsive, view}` every 250 ms (`view`: a pose arrived in the last 2 s,
  which is what lets the trial leave its "view" hold). The keyboard's steering ramps as the
  worker's does (full lock in 0.4 s, back to centre in 0.25 s).

A key press is (the key event's time, the seq of the control sent for it); its latency is the
receipt of the first pose whose tag's seq is that seq or later (the pose computed after the
simulation applied it). Presses are spaced by random intervals, so key events fall at random
phases of the 60 Hz control beat and of the simulation's tick."""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import viser
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.typing import Subprotocol

from server.stream.proxy import frame_messages
from server.testing.probe import camera_message

HZ = 60
STEER_RATE = 2.5  # keyboard: full lock in 0.4 s (web/static/js/control-worker.js)
CENTER_RATE = 4.0  # keyboard: back to centre in 0.25 s
POSE_NODE, TAG_NODE = "/psn_pose", "/psn_tag"  # server/stream/scene.py
KEYS = ("left", "right", "up", "down")


@dataclass
class Pose:
    received_ns: int  # time.monotonic_ns() as the frame came off the socket
    seq: int
    tick: int
    server_t: float  # time.time() at publication (the scene's tag)
    x: float
    y: float
    yaw: float


@dataclass
class Press:
    key: str
    down: bool
    at_ns: int  # the key event, time.monotonic_ns()
    at_wall: float  # the same instant on time.time() (to meet the pose's server_t)
    seq: int  # the control sent for it at once
    pose: Pose | None = None  # the first pose of that seq or later


@dataclass
class HeadlessClient:
    """One participant's page, minus the renderer. `async with client.open(): ...`."""

    base: str  # http://host:port of the app
    code: str
    view_url: str  # "/view/TOKEN/", from the participant's state
    poses: list[Pose] = field(default_factory=list)
    presses: list[Press] = field(default_factory=list)
    status: dict[str, Any] = field(default_factory=dict)
    sent: int = 0
    frames: int = 0
    _keys: dict[str, bool] = field(default_factory=lambda: dict.fromkeys(KEYS, False))
    _steer: float = 0.0
    _last: float = field(default_factory=time.monotonic)
    _seq: int = 0
    _control_ws: ClientConnection | None = None
    _waiting: list[Press] = field(default_factory=list)
    _pose: tuple[float, float, float] = (float("nan"),) * 3

    @property
    def token(self) -> str:
        return self.view_url.strip("/").split("/")[-1]

    # -- the control worker's rules ---------------------------------------------------------------

    def _control(self) -> tuple[float, float, float]:
        now = time.monotonic()
        dt, self._last = min(now - self._last, 0.1), now
        k = self._keys
        target = (1 if k["left"] else 0) - (1 if k["right"] else 0)
        s = self._steer
        if target != 0:
            rate = STEER_RATE + CENTER_RATE if s * target < 0 else STEER_RATE
            s += (1 if target > s else -1) * min(rate * dt, abs(target - s))
        elif s != 0:
            s -= (1 if s > 0 else -1) * min(CENTER_RATE * dt, abs(s))
        self._steer = s
        return s, 1.0 if k["up"] else 0.0, 1.0 if k["down"] else 0.0

    async def _send_control(self) -> int:
        steer, throttle, brake = self._control()
        seq, self._seq = self._seq, self._seq + 1
        assert self._control_ws is not None
        await self._control_ws.send(
            json.dumps(
                {
                    "type": "control",
                    "seq": seq,
                    "t": time.time() * 1000,
                    "steer": steer,
                    "throttle": throttle,
                    "brake": brake,
                }
            )
        )
        self.sent += 1
        return seq

    def _view_live(self) -> bool:
        return bool(self.poses) and time.monotonic_ns() - self.poses[-1].received_ns < 2e9

    async def _heartbeat(self) -> None:
        assert self._control_ws is not None
        await self._control_ws.send(
            json.dumps(
                {
                    "type": "heartbeat",
                    "visible": True,
                    "focused": True,
                    "responsive": True,
                    "view": self._view_live(),
                }
            )
        )

    def driving(self) -> bool:
        return self.status.get("phase") == "driving"

    async def key(self, key: str, down: bool) -> Press:
        """A key event: the new key state goes out at once in a control (as the worker does)."""
        at_ns, at_wall = time.monotonic_ns(), time.time()
        self._keys[key] = down
        seq = await self._send_control()
        press = Press(key, down, at_ns, at_wall, seq)
        self.presses.append(press)
        self._waiting.append(press)
        return press

    # -- the sockets ----------------------------------------------------------------------------

    @contextlib.asynccontextmanager
    async def open(self) -> AsyncIterator[HeadlessClient]:
        ws_base = self.base.replace("http", "ws", 1)
        async with (
            ws_connect(
                ws_base + self.view_url.rstrip("/"),
                subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
                max_size=None,
                compression=None,
                additional_headers={"Cookie": await view_cookie(self.base, self.code)},
            ) as view,
            ws_connect(f"{ws_base}/ws/p/{self.code}?view=1", close_timeout=0.5) as control,
        ):
            self._control_ws = control
            await view.send(camera_message(640, 400))
            tasks = [
                asyncio.create_task(self._read_view(view)),
                asyncio.create_task(self._read_control(control)),
                asyncio.create_task(self._beat()),
            ]
            try:
                yield self
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)

    async def _read_view(self, ws: ClientConnection) -> None:
        async for data in ws:
            received = time.monotonic_ns()
            if not isinstance(data, bytes):
                continue
            self.frames += 1
            tag = None
            for m in frame_messages(data):
                if m.get("type") != "SetPositionMessage":
                    continue
                if m.get("name") == POSE_NODE:
                    self._pose = tuple(m["position"])
                elif m.get("name") == TAG_NODE:
                    tag = m["position"]
            if tag is None:
                continue
            pose = Pose(received, int(tag[0]), int(tag[1]), float(tag[2]), *self._pose)
            self.poses.append(pose)
            if self._waiting:
                still = []
                for p in self._waiting:
                    if pose.seq >= p.seq:
                        p.pose = pose
                    else:
                        still.append(p)
                self._waiting = still

    async def _read_control(self, ws: ClientConnection) -> None:
        async for raw in ws:
            msg = json.loads(raw)
            if msg.get("type") == "status":
                self.status = msg

    async def _beat(self) -> None:
        """The worker's setInterval: a control every 1/60 s while driving, a heartbeat every
        15th beat."""
        period, k = 1.0 / HZ, 0
        next_at = time.monotonic()
        while True:
            if self.driving():
                await self._send_control()
            else:
                self._control()  # the steering model keeps its clock
            if k % (HZ // 4) == 0:
                await self._heartbeat()
            k += 1
            next_at += period
            delay = next_at - time.monotonic()
            if delay < -period:  # fell behind (a busy machine): no burst to catch up
                next_at, delay = time.monotonic(), 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def wait_until(self, check: Any, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not check():
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"headless client: condition not met in {timeout} s "
                    f"(status {self.status.get('phase')!r}, {len(self.poses)} poses)"
                )
            await asyncio.sleep(0.02)

    async def drive(self, presses: int, seed: int = 0) -> None:
        """Throttle held, then `presses` steering presses alternately left and right, each held
        0.12 s and released 0.08 s, both plus a uniform random part of one beat (the key
        events land at random phases of the 60 Hz beat). Waits for the last pose."""
        rng = random.Random(seed)
        await self.wait_until(lambda: self.driving() and len(self.poses) > 10)
        await self.key("up", True)
        await asyncio.sleep(0.3)
        for k in range(presses):
            key = ("left", "right")[k % 2]
            await self.key(key, True)
            await asyncio.sleep(0.12 + rng.uniform(0.0, 1.0 / HZ))
            await self.key(key, False)
            await asyncio.sleep(0.08 + rng.uniform(0.0, 1.0 / HZ))
        with contextlib.suppress(TimeoutError):
            await self.wait_until(lambda: not self._waiting, timeout=2.0)


def start_trial(base: str, code: str) -> str:
    """Consent, instructions and the controls check, then start the participant's trial; the
    view's address ("/view/TOKEN/")."""
    with httpx.Client(base_url=base, timeout=30) as c:
        for step, payload in (("consent", {"agree": True}), ("instructions", {}), ("controls", {})):
            c.post(f"/api/p/{code}/steps/{step}", json={"payload": payload})
        r = c.post(f"/api/p/{code}/trial", json={})
        r.raise_for_status()
        view_url = r.json().get("view_url")
    if not view_url:
        raise RuntimeError("the server serves no view (started without one?)")
    return str(view_url)


async def view_cookie(base: str, code: str) -> str:
    """The `Cookie` header that opens the participant's view to their page (the participant
    API sets it with the view's URL: server/api/view_access.py)."""
    async with httpx.AsyncClient(base_url=base, timeout=30) as c:
        r = await c.get(f"/api/p/{code}")
        r.raise_for_status()
        key = next((k.value for k in c.cookies.jar if k.name == "psn_view"), "")
    return f"psn_view={key}"


def server_path_samples(base: str, view_url: str) -> list[tuple[int, int, int]]:
    """(seq, received, written) in monotonic ns from a server started with
    PSNLAB_SERVER_PATH_TIMING=1 (server/stream/proxy.py); [] if it has timing off."""
    r = httpx.get(f"{base}{view_url.rstrip('/')}/-/server-path", timeout=10)
    if r.status_code == 404:
        return []
    r.raise_for_status()
    return [(int(s), int(a), int(b)) for s, a, b in r.json()["samples"]]


def run(base: str, code: str, presses: int, seed: int = 0) -> HeadlessClient:
    """Start `code`'s trial and drive it with `presses` steering presses; the client, with its
    presses and poses (the sockets closed)."""
    view_url = start_trial(base, code)

    async def main() -> HeadlessClient:
        client = HeadlessClient(base, code, view_url)
        async with client.open():
            await client.drive(presses, seed)
        return client

    return asyncio.run(main())
