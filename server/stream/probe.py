"""A minimal viser client without a browser: opens viser's WebSocket (directly or through the
proxy), reports a camera like a browser does (so the server drives its chase camera), and counts
what arrives. Used by the stream benchmark and the integration tests."""

from __future__ import annotations

import asyncio
import threading

import msgspec.msgpack
import viser
from viser import _messages
from websockets.asyncio.client import connect as ws_connect


def camera_message() -> bytes:
    """The message a browser sends when its camera moves (viser needs one before it lets the
    server set that client's camera)."""
    msg = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 10.0), fov=1.0, near=0.01, far=1000.0,
        image_height=540, image_width=960, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(msg.as_serializable_dict())


class ProbeClient:
    """A background thread holding one viser WebSocket open at `url` (ws://...)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.frames = 0
        self.bytes = 0
        self.subprotocol: str | None = None
        self.close_code: int | None = None
        self._connected = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if not self._connected.wait(10.0):
            raise TimeoutError(f"no viser connection at {url}")

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with ws_connect(self.url, subprotocols=[f"viser-v{viser.__version__}"],
                              max_size=None, compression=None) as ws:
            self.subprotocol = ws.subprotocol
            await ws.send(camera_message())
            self._connected.set()
            reader = asyncio.create_task(self._read(ws))
            await self._stop.wait()
            reader.cancel()
            self.close_code = ws.close_code

    async def _read(self, ws) -> None:  # noqa: ANN001
        async for data in ws:
            self.frames += 1
            self.bytes += len(data)

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5.0)
