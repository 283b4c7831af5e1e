"""The non-rendering client of `psnlab bench e2e` against a real server: it drives a trial over
the page's two WebSockets (controls; viser's view protocol through the app's proxy), the poses it
reads reflect its controls, and the server-path timing (server/stream/proxy.py) produces
samples. No wall-clock thresholds: only that things arrive, in order, and move."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import zstandard

from server.bench import headless_client
from server.bench.e2e import PROTOCOL
from server.stream.proxy import SERVER_PATH_ENV, ServerPath, frame_messages, pose_tag
from server.testing.harness import LiveServer


def _frame(messages: list[dict]) -> bytes:
    """A frame as viser 1.1.1's server writes one (no binary buffers)."""
    inner = msgspec.msgpack.encode(
        {"messages": messages, "timestampSec": 0.0, "binaryBufferLengths": []}
    )
    compressed = zstandard.ZstdCompressor(level=1).compress(inner)
    return len(inner).to_bytes(8, "little") + len(compressed).to_bytes(8, "little") + compressed


def _tag(seq: int) -> dict:
    return {"type": "SetPositionMessage", "name": "/psn_tag", "position": [seq, 3.0, 1.5]}


def test_server_path_links_controls_to_the_pose_that_reflects_them() -> None:
    frame = _frame([{"type": "SetPositionMessage", "name": "/world", "position": [1, 2, 3]}])
    assert frame_messages(frame)[0]["name"] == "/world"
    assert pose_tag(frame) is None
    assert pose_tag(_frame([_tag(4), _tag(6)])) == (6.0, 3.0, 1.5)  # the newest tag

    off = ServerPath()
    off.control("tok", 1, 1.0)
    off.frame("tok", _frame([_tag(1)]))
    assert off.samples("tok") == []  # off by default: nothing kept

    sp = ServerPath()
    sp.enabled = True
    for seq in (1, 2, 3):
        sp.control("tok", seq, 1.0 + seq / 1000)
    sp.frame("tok", _frame([_tag(2)]))  # reflects 1 and 2, not 3
    sp.frame("other", _frame([_tag(9)]))  # another participant's view
    sp.frame("tok", (10).to_bytes(8, "little") + (8).to_bytes(8, "little") + b"garbage!")
    assert [s for s, _, _ in sp.samples("tok")] == [1, 2]
    assert sp.samples("other") == []
    sp.frame("tok", _frame([_tag(3)]))
    assert [s for s, _, _ in sp.samples("tok")] == [1, 2, 3]
    sp.control("tok", 0, 2.0)  # a new page: its seq starts again
    sp.frame("tok", _frame([_tag(0)]))
    assert [s for s, _, _ in sp.samples("tok")] == [1, 2, 3, 0]


def test_headless_client_drives_a_trial_and_sees_its_poses(tmp_path: Path) -> None:
    proto = tmp_path / "e2e.yaml"
    proto.write_text(PROTOCOL)
    server = LiveServer(
        f"sqlite:///{tmp_path / 'e2e.sqlite'}", tmp_path / "server.log", {SERVER_PATH_ENV: "1"}
    )
    code = server.create_study(str(proto), 1)[0]
    server.start()
    try:
        client = headless_client.run(server.base, code, presses=4, seed=1)
        samples = headless_client.server_path_samples(server.base, client.view_url)
    finally:
        server.stop()

    assert client.frames > 0 and len(client.poses) > 10
    ticks = [p.tick for p in client.poses]
    assert ticks == sorted(ticks)
    throttle, *steering = client.presses
    assert throttle.key == "up" and len(steering) == 8  # 4 presses, each down and up
    for press in client.presses:  # every key change met a pose computed after it
        assert press.pose is not None and press.pose.seq >= press.seq
        assert press.pose.received_ns > press.at_ns
    # the car moves after the throttle: the pose it answers and the last are metres apart
    assert throttle.pose is not None
    last = client.poses[-1]
    assert math.dist((throttle.pose.x, throttle.pose.y), (last.x, last.y)) > 1.0

    # the server's part: controls stamped as they arrive, poses as written, for the presses too
    assert samples
    assert all(written > received for _, received, written in samples)
    stamped = {s for s, _, _ in samples}
    assert {p.seq for p in client.presses} <= stamped
