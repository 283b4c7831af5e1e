"""The participant's 3D view socket through nginx with the shipped configuration: with
PSNLAB_VIEW_DIRECT=1 nginx connects it to the participant's view server itself and the app
holds no connection to that server; without, the app relays it as before. Either way an
unknown view, or one asked for without its participant's page cookie, is refused and the page
comes from the app."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import pytest
import websockets
from websockets.typing import Subprotocol

from server.bench import procs
from server.bench.nginx import Nginx
from server.stream.proxy import UPSTREAM_HEADER, frame_messages
from server.study.hosts import route_key
from server.testing.harness import LiveServer
from tests.support.scripted import Scripted
from tests.support.waiting import wait_until

PROTOCOL = "tests/data/two_hosts.yaml"  # one 30 s racing trial
VISER = [Subprotocol("viser-v1.1.1")]


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = fd.readlink().as_posix()
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def _tcp(pid: int) -> list[tuple[int, int, str]]:
    """(local port, remote port, state) of the IPv4 TCP sockets process `pid` holds."""
    mine = _socket_inodes(pid)
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if int(f[9]) in mine:
            out.append((int(f[1].split(":")[1], 16), int(f[2].split(":")[1], 16), f[3]))
    return out


def _view_port(root: int) -> int:
    """The port the one participant worker's view server listens on."""
    (worker,) = procs.workers(root)
    (port,) = {local for local, _, state in _tcp(worker) if state == "0A"}  # LISTEN
    return port


@pytest.mark.parametrize("direct", [True, False], ids=["direct", "relayed"])
def test_the_view_socket_through_nginx(direct: bool, tmp_path: Path) -> None:
    server = LiveServer(
        f"sqlite:///{tmp_path / 'db.sqlite'}",
        tmp_path / "host.log",
        {"PSNLAB_VIEW_DIRECT": "1" if direct else "0"},
    )
    (code,) = server.create_study(PROTOCOL, 1)
    server.start()
    try:
        with Nginx([f"127.0.0.1:{server.port}"]) as proxy:
            p = Scripted(proxy.base, code)
            p.to_first_trial()
            ws_base = proxy.base.replace("http", "ws")

            async def run() -> None:
                async with websockets.connect(f"{ws_base}/ws/p/{code}") as control:
                    state = await asyncio.to_thread(p.start_trial)
                    view_path = state["view_url"].rstrip("/")
                    # the view opens to its participant's page: the cookie the API gave it
                    key = next(c.value for c in p.http.cookies.jar if c.name == "psn_view")
                    cookie = {"Cookie": f"psn_view={key}"}
                    await control.send(
                        json.dumps({"type": "control", "seq": 0, "t": 0, "steer": 0.0})
                    )
                    assert server.proc is not None
                    port = _view_port(server.proc.pid)
                    lookup = httpx.get(server.base + view_path + "/-/upstream", headers=cookie)
                    assert httpx.get(server.base + view_path + "/-/upstream").status_code == 404
                    if direct:
                        assert lookup.status_code == 204
                        assert lookup.headers[UPSTREAM_HEADER] == f"127.0.0.1:{port}"
                    else:
                        assert lookup.status_code == 404
                    # from outside, the lookup is nginx's own
                    assert httpx.get(proxy.base + view_path + "/-/upstream").status_code == 404
                    # the page itself (and its assets) always come from the app
                    page = httpx.get(proxy.base + view_path + "/", headers=cookie)
                    assert page.status_code == 200 and "<script>" in page.text
                    # without it (a copied URL) the view is not there, on either path
                    assert httpx.get(proxy.base + view_path + "/").status_code == 404
                    with pytest.raises(websockets.InvalidStatus):
                        async with websockets.connect(ws_base + view_path, subprotocols=VISER):
                            pass
                    async with websockets.connect(
                        ws_base + view_path,
                        subprotocols=VISER,
                        max_size=None,
                        additional_headers=cookie,
                    ) as view:
                        frame = await asyncio.wait_for(view.recv(), 30)  # the scene's replay
                        assert isinstance(frame, bytes) and frame_messages(frame)
                        app = server.proc.pid

                        def app_to_view() -> list[tuple[int, int, str]]:  # ESTABLISHED
                            return [c for c in _tcp(app) if c[1] == port and c[2] == "01"]

                        if direct:  # nginx holds the view server's only client connection
                            assert app_to_view() == []
                            worker = procs.workers(server.proc.pid)[0]
                            peers = [c for c in _tcp(worker) if c[0] == port and c[2] == "01"]
                            assert len(peers) == 1
                        else:
                            wait_until(lambda: len(app_to_view()) == 1, 10)
                    # an unknown view is refused through either path
                    with pytest.raises(websockets.InvalidStatus):
                        async with websockets.connect(
                            f"{ws_base}/view/{route_key(code)}.not-a-view", subprotocols=VISER
                        ):
                            pass

            asyncio.run(run())
    finally:
        server.stop()
