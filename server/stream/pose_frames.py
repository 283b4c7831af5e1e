"""The per-tick poses of the 3D view as one frame, written straight to each viewer's socket.

viser's own path for a property set costs, per message, an object, its buffer's lock and
redundancy index, and a wakeup of viser's event loop; per batch, a window loop that creates
tasks, waits with timeouts and reflects over each message's dataclass fields to serialise it.
At 60 Hz with seven pose messages a tick that was about half of what a participant's worker
spends on the view (docs/performance.md, "The view's poses bypass viser's message buffer").

`PoseFrames.publish` does the same work once a tick: the messages as plain dicts, one msgpack
encoding, one zstd frame in viser 1.1.1's wire format (what `viser.infra._infra._message_producer`
sends; tests/unit/test_pose_frames.py decodes both), one wakeup of viser's loop, and one write
per connected viewer. A viewer whose previous frame is still being written (a slow network)
skips this one: every frame carries the whole per-tick pose, so the next one replaces it.

A viewer that connects later gets the scene from viser's persistent buffer. That buffer holds
one SetPosition / SetOrientation message per node and attribute; `publish` writes the newest
values into it in place, so the newcomer's first frame shows the current pose without any
message being queued (and re-sent to everyone) per tick. Relies on viser's internals, reached
only through `server/stream/viser_adapter.py`, which refuses any viser but the pinned one.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable, Sequence
from typing import Any

import msgspec
import numpy as np
import websockets
import zstandard

from server.stream import viser_adapter
from server.stream.viser_adapter import node_state, queue_scene_message

MESSAGE_TYPES = {
    "position": viser_adapter.SetPositionMessage,
    "wxyz": viser_adapter.SetOrientationMessage,
}


class PoseFrames:
    """One viser server's per-tick pose frames: `publish([(node, "position", (x, y, z)), ...])`."""

    def __init__(self, server: Any) -> None:
        self._ws = viser_adapter.ServerSockets(server)  # viser's loop and live sockets
        self._zstd = zstandard.ZstdCompressor(level=1)  # the level viser's producer uses
        self._kept: dict[tuple[str, str], Any] = {}  # (node, attr) -> its persistent message
        self._writing: set[int] = set()  # viewers whose last frame is still being written
        self._tasks: set[Any] = set()
        self.frames_skipped = 0  # frames a busy viewer did not get (the next one replaced it)

    def publish(self, poses: Iterable[tuple[Any, str, Sequence[float] | np.ndarray]]) -> None:
        """Set each node's `attr` ("position" or "wxyz") to its values and send them all, in
        this order, as one frame to every connected viewer. Called from one thread (the tick's)."""
        messages = []
        for node, attr, values in poses:
            impl = node_state(node)
            vals = tuple(map(float, values))
            current = getattr(impl, attr)
            if len(vals) != len(current):
                raise ValueError(f"{attr} takes {len(current)} values, got {len(vals)}")
            current[:] = vals  # the handle reads back what was sent
            kept = self._kept.get((impl.name, attr))
            if kept is None:  # first time: one message through viser's buffer, kept there
                kept = MESSAGE_TYPES[attr](impl.name, vals)
                queue_scene_message(impl, kept)  # stamps the scene's owner
                self._kept[(impl.name, attr)] = kept
            else:
                setattr(kept, attr, vals)  # the newest pose for viewers that connect later
            messages.append(
                {"name": impl.name, attr: vals, "owner": kept.owner, "type": type(kept).__name__}
            )
        frame = self._encode(messages)
        loop = self._ws.loop
        if loop is None:
            return
        try:
            loop.call_soon_threadsafe(self._send, loop, frame)
        except RuntimeError:  # viser's loop is closed (the server stopped): nobody to send to
            pass

    def _encode(self, messages: list[dict[str, Any]]) -> bytes:
        """viser's wire format: sizes of the msgpack payload and of its zstd frame (8 bytes
        each, little-endian), the frame, then binary buffers (none here)."""
        inner = msgspec.msgpack.encode(
            {"messages": messages, "timestampSec": time.perf_counter(), "binaryBufferLengths": ()}
        )
        packed = self._zstd.compress(inner)
        return len(inner).to_bytes(8, "little") + len(packed).to_bytes(8, "little") + packed

    # -- on viser's event loop ----------------------------------------------------------------

    def _send(self, loop: asyncio.AbstractEventLoop, frame: bytes) -> None:
        for client_id, connection in list(self._ws.connections.items()):
            if client_id in self._writing:
                self.frames_skipped += 1
                continue
            self._writing.add(client_id)
            task = loop.create_task(self._write(client_id, connection, frame))
            self._tasks.add(task)  # a task nobody references may be collected mid-write
            task.add_done_callback(self._tasks.discard)

    async def _write(self, client_id: int, connection: Any, frame: bytes) -> None:
        try:
            await connection.send(frame)
        except websockets.ConnectionClosed:  # viser's handler removes the viewer
            pass
        finally:
            self._writing.discard(client_id)
