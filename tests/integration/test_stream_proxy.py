"""viser through the app's origin: a real viser server with the racing scene, our proxy router
inside a real FastAPI app served by uvicorn on 127.0.0.1, and real HTTP and WebSocket clients."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import viser
import websockets
from fastapi import FastAPI
from websockets.asyncio.client import connect as ws_connect

from server.sim import make_task
from server.stream.proxy import make_view_router
from server.stream.scene import ParticipantScene
from server.stream.viser_host import ViserHost
from server.testing.probe import LiveApp, ProbeClient
from tests.support.waiting import wait_until


@pytest.fixture
def view() -> Iterator[dict]:
    host = ViserHost()
    scene = ParticipantScene(host.server, make_task("racing").geometry())
    ports = {"tok": host.port}
    app = FastAPI()
    app.include_router(make_view_router(ports.get))
    with LiveApp(app) as live:
        yield {"host": host, "scene": scene, "ports": ports, "live": live}
    host.stop()


def test_page_is_served_with_our_script(view: dict) -> None:
    base = view["live"].url
    r = httpx.get(f"{base}/view/tok/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    head = r.text[: r.text.index("</head>")]
    # Ours runs first: before viser's own (module) script in the same <head>.
    assert head.index("__psnView") < head.index("<script", head.index("__psnView"))
    assert "Document.prototype.hasFocus" in head
    assert "Viser client" in r.text

    redirect = httpx.get(f"{base}/view/tok?x=1", follow_redirects=False)
    assert redirect.status_code == 307
    assert redirect.headers["location"] == "/view/tok/?x=1"

    assert httpx.get(f"{base}/view/nope/").status_code == 404
    assert httpx.get(f"{base}/view/nope").status_code == 404
    assert httpx.get(f"{base}/view/tok/no-such-file.js").status_code == 404


def test_websocket_through_the_proxy_drives_a_client(view: dict) -> None:
    host: ViserHost = view["host"]
    probe = ProbeClient(f"ws://127.0.0.1:{view['live'].port}/view/tok")
    try:
        assert probe.subprotocol == f"viser-v{viser.__version__}"
        wait_until(lambda: len(host.server.get_clients()) == 1, 5, interval=0.02)
        (client,) = host.server.get_clients().values()
        # The camera report the probe sent travelled upstream through the proxy.
        wait_until(lambda: client.camera.update_timestamp > 0.0, 5, interval=0.02)
        assert np.allclose(client.camera.position, (0.0, 0.0, 10.0))
        # ...and the scene (its full replay, then every tick) comes back down.
        wait_until(lambda: probe.frames > 0, 5, interval=0.02)
        before = probe.frames
        for k in range(30):
            view["scene"].update(np.array([10.0 + k, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0]), seq=k)
            time.sleep(1 / 60)
        wait_until(lambda: probe.frames >= before + 20, 5, interval=0.02)
    finally:
        probe.close()
    wait_until(lambda: len(host.server.get_clients()) == 0, 5, interval=0.02)


def test_unknown_view_and_wrong_version_are_refused(view: dict) -> None:
    port = view["live"].port

    async def run() -> tuple[int | None, int | None]:
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            async with ws_connect(
                f"ws://127.0.0.1:{port}/view/nope", subprotocols=["viser-v1.1.1"]
            ):
                pass
        async with ws_connect(
            f"ws://127.0.0.1:{port}/view/tok", subprotocols=["viser-v0.0.1"]
        ) as ws:
            with pytest.raises(websockets.exceptions.ConnectionClosed):
                await asyncio.wait_for(ws.recv(), 5.0)
            return refused.value.response.status_code, ws.close_code

    status, code = asyncio.run(run())
    assert status == 403
    assert code == 1002  # viser's version-mismatch code, passed through unchanged


def test_lookup_is_asked_again_on_each_connection(view: dict) -> None:
    """A view whose runner moved to a new viser server reconnects to the new one."""
    old: ViserHost = view["host"]
    new = ViserHost()
    try:
        view["ports"]["tok"] = new.port
        probe = ProbeClient(f"ws://127.0.0.1:{view['live'].port}/view/tok")
        try:
            wait_until(lambda: len(new.server.get_clients()) == 1, 5, interval=0.02)
            assert len(old.server.get_clients()) == 0
        finally:
            probe.close()
    finally:
        new.stop()


def test_upstream_gone_closes_the_browser_side(view: dict) -> None:
    probe = ProbeClient(f"ws://127.0.0.1:{view['live'].port}/view/tok")
    try:
        wait_until(lambda: probe.frames > 0, 5, interval=0.02)
        view["host"].stop()
        wait_until(lambda: probe.closed, 8, interval=0.02)
    finally:
        probe.close()
