"""`PoseFrames` sends what viser's own pose setters would have sent (same messages, same wire
format, one frame a tick), keeps viser's record of the scene current for viewers that connect
later, and neither piles up frames for a viewer that stops reading nor leaves it on a stale pose.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import msgspec
import pytest
import viser
from viser import _messages
from websockets.sync.client import ClientConnection, connect

from server.stream.pose_frames import PoseFrames
from server.stream.proxy import frame_messages
from server.stream.viser_host import ViserHost


def _viewer(host: ViserHost, **kwargs: Any) -> ClientConnection:
    return connect(
        f"ws://127.0.0.1:{host.port}/",
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        max_size=None,
        compression=None,
        **kwargs,
    )


def _until_replayed(ws: ClientConnection) -> list[dict[str, Any]]:
    """Every message of the scene's replay (what viser sends a viewer when it connects)."""
    seen: list[dict[str, Any]] = []
    while True:
        messages = frame_messages(ws.recv(timeout=10))  # type: ignore[arg-type]
        seen += messages
        if any(m["type"] == "ReplayDoneMessage" for m in messages):
            return seen


def _next_frame_with(ws: ClientConnection, name: str) -> list[dict[str, Any]]:
    while True:
        messages = frame_messages(ws.recv(timeout=10))  # type: ignore[arg-type]
        if any(m.get("name") == name for m in messages):
            return messages


def _writes_pending(host: ViserHost, frames: PoseFrames) -> int:
    """Frame writes not yet done, counted on viser's loop (which owns the set of them)."""

    async def count() -> int:
        return sum(not task.done() for task in frames._tasks)

    loop = host.server._websock_server._background_event_loop
    assert loop is not None
    return asyncio.run_coroutine_threadsafe(count(), loop).result(timeout=10)


def test_a_frame_holds_the_messages_viser_would_send_in_order() -> None:
    with ViserHost() as host:
        a = host.server.scene.add_frame("/a", show_axes=False)
        b = host.server.scene.add_frame("/b", show_axes=False)
        frames = PoseFrames(host.server)
        with _viewer(host) as ws:
            _until_replayed(ws)
            frames.publish([(a, "position", (1, 2, 3.5)), (b, "wxyz", (0.6, 0.0, 0.0, 0.8))])
            got = _next_frame_with(ws, "/a")
        expected = []
        for node, message in (
            (a, _messages.SetPositionMessage("/a", (1.0, 2.0, 3.5))),
            (b, _messages.SetOrientationMessage("/b", (0.6, 0.0, 0.0, 0.8))),
        ):
            message.owner = node._impl.api._owner_id
            expected.append(
                msgspec.msgpack.decode(msgspec.msgpack.encode(message.as_serializable_dict()))
            )
        assert got == expected
        assert tuple(a.position) == (1.0, 2.0, 3.5)  # the handles read back what was sent
        assert tuple(b.wxyz) == (0.6, 0.0, 0.0, 0.8)


def test_a_viewer_that_connects_later_gets_the_newest_pose_once() -> None:
    with ViserHost() as host:
        car = host.server.scene.add_frame("/car", show_axes=False)
        frames = PoseFrames(host.server)
        for k in range(50):
            frames.publish([(car, "position", (float(k), 0.0, 0.0))])
        with _viewer(host) as ws:
            replay = _until_replayed(ws)
        poses = [m for m in replay if m["type"] == "SetPositionMessage" and m["name"] == "/car"]
        assert [p["position"] for p in poses] == [[49.0, 0.0, 0.0]]


def test_a_vector_of_the_wrong_length_is_refused() -> None:
    with ViserHost() as host:
        node = host.server.scene.add_frame("/n", show_axes=False)
        with pytest.raises(ValueError, match="position takes 3 values"):
            PoseFrames(host.server).publish([(node, "position", (1.0, 2.0))])


def test_a_viewer_that_stops_reading_skips_frames_then_gets_the_newest() -> None:
    with ViserHost() as host:
        car = host.server.scene.add_frame("/car", show_axes=False)
        frames = PoseFrames(host.server)
        # max_queue: the client stops reading its socket after 4 unread frames, so the
        # server's writes back up once the socket buffers are full
        with _viewer(host, max_queue=4) as ws:
            _until_replayed(ws)
            k = 0
            deadline = time.monotonic() + 60
            while frames.frames_skipped == 0:
                assert time.monotonic() < deadline, "the stalled viewer's writes never backed up"
                frames.publish([(car, "position", (float(k), 0.0, 0.0))])
                k += 1
            # the viewer's write is stuck (not just the loop lagging the publisher): then a
            # thousand more frames are all skipped, none queued behind it
            while _writes_pending(host, frames) != 1:
                assert time.monotonic() < deadline, "the stalled viewer's write never stuck"
                for _ in range(200):
                    frames.publish([(car, "position", (float(k), 0.0, 0.0))])
                    k += 1
            skipped = frames.frames_skipped
            for _ in range(1000):
                frames.publish([(car, "position", (float(k), 0.0, 0.0))])
                k += 1
            assert _writes_pending(host, frames) == 1  # one write for the one viewer, no pile
            assert frames.frames_skipped - skipped == 1000
            newest: list[Any] = []
            deadline = time.monotonic() + 60
            while newest != [-1.0, 0.0, 0.0]:  # read on; the next frame after the backlog is sent
                assert time.monotonic() < deadline, "the newest pose never arrived"
                frames.publish([(car, "position", (-1.0, 0.0, 0.0))])
                for m in frame_messages(ws.recv(timeout=10)):  # type: ignore[arg-type]
                    if m.get("name") == "/car":
                        newest = m["position"]
