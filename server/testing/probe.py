"""A minimal viser client without a browser: opens viser's WebSocket (directly or through the
proxy), reports a camera like a browser does (so the server drives its chase camera), and counts
what arrives. Used by the stream benchmark and the integration tests."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import msgspec.msgpack
import viser
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.typing import Subprotocol

from server.stream.viser_adapter import ViewerCameraMessage


def camera_message(width: int = 960, height: int = 540) -> bytes:
    """The message a browser sends when its camera is mounted or moves (viser needs one before
    it lets the server set that client's camera), for a canvas of width x height pixels."""
    msg = ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, 0.0, 10.0),
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=height,
        image_width=width,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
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
        self.closed = False  # the server side ended the connection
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
        async with ws_connect(
            self.url,
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            compression=None,
        ) as ws:
            self.subprotocol = ws.subprotocol
            await ws.send(camera_message())
            self._connected.set()
            reader = asyncio.create_task(self._read(ws))
            await self._stop.wait()
            reader.cancel()

    async def _read(self, ws: ClientConnection) -> None:
        async for data in ws:
            self.frames += 1
            self.bytes += len(data)
        self.closed = True
        self.close_code = ws.close_code

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5.0)


class LiveApp:
    """A FastAPI app served by uvicorn on 127.0.0.1 and a free port, in a background thread
    (the benchmark and the tests reach the proxy the way a browser does)."""

    def __init__(self, app: Any) -> None:  # an ASGI app
        import uvicorn

        config = uvicorn.Config(
            app,
            host="127.0.0.1",
            port=0,
            log_level="warning",
            ws="websockets-sansio",
            lifespan="off",
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10.0
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        self.port: int = self._server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(10.0)

    def __enter__(self) -> LiveApp:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
