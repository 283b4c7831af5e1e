"""`stream.viser_adapter` is written against the pinned viser, finds every private name it uses on
a real running server, and refuses another version (or a server lacking a name) with an error
that names both versions and what is missing."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest
import viser

from server.stream import viser_adapter
from server.stream.viser_adapter import (
    VISER_VERSION,
    ServerSockets,
    ViserMismatch,
    check_server,
    check_version,
    missing_fields,
    missing_on_classes,
    node_state,
)

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_the_adapter_is_written_against_the_pinned_and_installed_viser() -> None:
    dependencies = tomllib.loads(PYPROJECT.read_text())["project"]["dependencies"]
    pins = [m.group(1) for d in dependencies if (m := re.fullmatch(r"viser==(\S+)", d.strip()))]
    assert pins == [VISER_VERSION]
    assert viser.__version__ == VISER_VERSION
    assert missing_on_classes() == []


def test_a_running_server_has_every_attribute_the_adapter_uses() -> None:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        check_server(server)
        sockets = ServerSockets(server)
        assert sockets.loop is not None and sockets.loop.is_running()
        assert sockets.connections == {}  # no viewer yet
        node = server.scene.add_frame("/a", show_axes=False, position=(1.0, 2.0, 3.0))
        state = node_state(node)
        assert state.name == "/a"
        assert state.position is node.position  # the array the handle reads back
        viser_adapter.queue_scene_message(state, viser_adapter.SetPositionMessage("/a", (4, 5, 6)))
        viser_adapter.queue_message(
            server.scene, viser_adapter.SetOrientationMessage("/a", (1, 0, 0, 0))
        )
    finally:
        server.stop()


def test_another_version_is_refused_naming_both_versions() -> None:
    check_version(VISER_VERSION)
    with pytest.raises(ViserMismatch) as raised:
        check_version("1.2.0")
    message = str(raised.value)
    assert "viser==1.2.0" in message and f"viser=={VISER_VERSION}" in message


def test_a_server_lacking_an_attribute_is_refused_naming_it() -> None:
    bare = SimpleNamespace(scene=SimpleNamespace())
    with pytest.raises(ViserMismatch) as raised:
        check_server(bare, installed="1.2.0")
    message = str(raised.value)
    assert "viser==1.2.0" in message and f"viser=={VISER_VERSION}" in message
    assert "ViserServer._websock_server" in message
    assert "SceneApi._websock_interface" in message

    half = SimpleNamespace(
        _websock_server=SimpleNamespace(_background_event_loop=None),
        scene=SimpleNamespace(_websock_interface=object()),
    )
    with pytest.raises(ViserMismatch, match=r"missing: WebsockServer\._live_connections\."):
        check_server(half)
    with pytest.raises(ViserMismatch, match="WebsockServer._live_connections"):
        ServerSockets(half)  # type: ignore[arg-type]


def test_a_message_class_lacking_a_field_is_named() -> None:
    @dataclasses.dataclass
    class SetPositionMessage:  # a stand-in for another version's message: no `owner`
        name: str
        position: tuple[float, float, float]

    assert missing_fields(SetPositionMessage, ("name", "position", "owner")) == [
        "SetPositionMessage.owner"
    ]
    assert missing_fields(viser_adapter.SetPositionMessage, ("name", "position", "owner")) == []
