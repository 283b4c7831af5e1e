"""The one module of the view that touches viser's private internals.

The view sends its per-tick poses straight to viser's sockets (`pose_frames.PoseFrames`) and
queues its sky image without viser's image encoder (`scene.ParticipantScene`); both need names
viser does not publish: its WebsockServer (event loop, live client sockets), a scene node's
state, the scene API's message queue and the message classes of `viser._messages` (also the
browser's camera message that `server/testing/probe.py`, a headless test client, sends). The
project reaches them here and nowhere else.

viser is pinned exactly (`VISER_VERSION`, the same pin as pyproject.toml; the browser client
refuses a server of any other version anyway). A different viser fails loudly instead of
serving a blank view: importing this module raises `ViserMismatch`, naming the installed and
the expected version, when the versions differ or a class lacks a name used here, and
`check_server` (run by `viser_host.ViserHost` on the server it starts, before the proxy is
given its port, and by `ServerSockets`) does the same for the attributes viser sets on a
running server.

Everything the per-tick path calls is resolved once: `ServerSockets(server)` holds the loop and
the dict of live sockets (viser sets both once, when its server starts, and never rebinds
them), and `node_state` is an attribute getter.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

import viser

VISER_VERSION = "1.1.1"  # = the pin in pyproject.toml (tests/unit/test_viser_adapter.py)


class ViserMismatch(RuntimeError):
    """The installed viser is not the one this adapter is written against."""


def mismatch_message(installed: str, missing: Sequence[str] = ()) -> str:
    """What `ViserMismatch` says: both versions and the names that are missing, if any."""
    text = (
        f"server/stream/viser_adapter.py is written against viser=={VISER_VERSION}, "
        f"installed is viser=={installed}"
    )
    if missing:
        text += f"; missing: {', '.join(missing)}"
    return text + f". Install viser=={VISER_VERSION} (pyproject.toml) or port the adapter."


def check_version(installed: str) -> None:
    """Raise `ViserMismatch` unless `installed` is `VISER_VERSION`."""
    if installed != VISER_VERSION:
        raise ViserMismatch(mismatch_message(installed))


def missing_attributes(obj: object, label: str, names: Iterable[str]) -> list[str]:
    """`label.name` for each of `names` that `obj` lacks."""
    return [f"{label}.{name}" for name in names if not hasattr(obj, name)]


def missing_fields(cls: type, names: Iterable[str]) -> list[str]:
    """`Class.field` for each of `names` that the dataclass `cls` does not declare."""
    declared = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else ()
    return [f"{cls.__name__}.{name}" for name in names if name not in declared]


# The version first: the private modules below may not exist in another version.
check_version(viser.__version__)

from viser import _messages  # noqa: E402
from viser._scene_handles import _SceneNodeHandleState  # noqa: E402
from viser.infra import WebsockMessageHandler, WebsockServer  # noqa: E402

if TYPE_CHECKING:
    import asyncio

    from websockets.asyncio.server import ServerConnection

SetPositionMessage = _messages.SetPositionMessage
SetOrientationMessage = _messages.SetOrientationMessage
BackgroundImageMessage = _messages.BackgroundImageMessage
ViewerCameraMessage = _messages.ViewerCameraMessage  # what a browser sends (testing/probe.py)
NodeState = _SceneNodeHandleState

# What this module reads on viser's classes (checked at import) ...
_MESSAGE_FIELDS: dict[type, tuple[str, ...]] = {
    SetPositionMessage: ("name", "position", "owner"),
    SetOrientationMessage: ("name", "wxyz", "owner"),
    BackgroundImageMessage: ("format", "rgb_data", "depth_data"),
    ViewerCameraMessage: ("wxyz", "position", "fov", "image_height", "image_width", "look_at"),
    NodeState: ("name", "api", "position", "wxyz"),
}
_CLASS_ATTRIBUTES: tuple[tuple[object, str, tuple[str, ...]], ...] = (
    (viser.SceneApi, "SceneApi", ("_queue_scene_message",)),
    (WebsockMessageHandler, "WebsockMessageHandler", ("queue_message",)),
)
# ... and on a running server's objects (checked by `check_server`).
SERVER_ATTRIBUTES = ("_websock_server",)
WEBSOCK_SERVER_ATTRIBUTES = ("_background_event_loop", "_live_connections")
SCENE_ATTRIBUTES = ("_websock_interface",)


def missing_on_classes() -> list[str]:
    """The names this module needs that viser's classes lack."""
    missing = []
    for cls, fields in _MESSAGE_FIELDS.items():
        missing += missing_fields(cls, fields)
    for owner, label, names in _CLASS_ATTRIBUTES:
        missing += missing_attributes(owner, label, names)
    # `_impl` is set per handle; its class declares it
    declared = (vars(c).get("__annotations__", {}) for c in viser.SceneNodeHandle.__mro__)
    if not any("_impl" in names for names in declared):
        missing.append("SceneNodeHandle._impl")
    return missing


def check_classes(installed: str) -> None:
    """Raise `ViserMismatch` if viser's classes lack a name used here."""
    missing = missing_on_classes()
    if missing:
        raise ViserMismatch(mismatch_message(installed, missing))


def check_server(server: Any, installed: str = viser.__version__) -> None:
    """Raise `ViserMismatch` if a running `viser.ViserServer` lacks an attribute used here."""
    missing = missing_attributes(server, "ViserServer", SERVER_ATTRIBUTES)
    ws = getattr(server, "_websock_server", None)
    if ws is not None:
        missing += missing_attributes(ws, "WebsockServer", WEBSOCK_SERVER_ATTRIBUTES)
    scene = getattr(server, "scene", None)
    missing += missing_attributes(scene, "SceneApi", SCENE_ATTRIBUTES)
    if missing:
        raise ViserMismatch(mismatch_message(installed, missing))


check_classes(viser.__version__)


# -- what pose_frames.py and scene.py call --------------------------------------------------


class ServerSockets:
    """A running viser server's event loop and its live client sockets (client id -> socket),
    resolved once (after `check_server`)."""

    __slots__ = ("connections", "loop")

    def __init__(self, server: viser.ViserServer) -> None:
        check_server(server)
        ws: WebsockServer = server._websock_server
        self.loop: asyncio.AbstractEventLoop | None = ws._background_event_loop
        self.connections: dict[int, ServerConnection] = ws._live_connections  # viser's own dict


# A scene node handle's state (`.name`, `.position`, `.wxyz`, `.api`): the arrays its handle
# reads back. An attribute getter, as cheap as the attribute itself.
node_state: Callable[[viser.SceneNodeHandle], NodeState] = operator.attrgetter("_impl")


def queue_scene_message(state: NodeState, message: _messages.Message) -> None:
    """Queue a name-keyed scene message through the node's scene API, which stamps its owner
    and keeps it in viser's persistent buffer (what viser's own setters do)."""
    state.api._queue_scene_message(message)


def queue_message(scene: viser.SceneApi, message: _messages.Message) -> None:
    """Queue a message on the scene's socket interface as it is (no owner stamp)."""
    scene._websock_interface.queue_message(message)
