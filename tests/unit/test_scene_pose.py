"""`scene.assign_pose` does what viser's own position / wxyz setters do (same stored vector, same
message, nothing sent for an unchanged value), so the per-tick view update can skip the setters'
casts and `np.allclose` without changing what clients receive."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from server.stream.scene import assign_pose
from server.stream.viser_host import ViserHost


def _recorded(node: Any) -> list[Any]:
    """Messages the node's scene queues from now on (recorded, then queued as before)."""
    api = node._impl.api
    queue, seen = api._queue_scene_message, []

    def record(message: Any) -> None:
        seen.append(message)
        queue(message)

    api._queue_scene_message = record
    return seen


def _fields(message: Any) -> tuple[str, dict[str, Any]]:
    """A message's kind and fields, without the node's name (the two nodes differ by name)."""
    fields = dataclasses.asdict(message)
    fields.pop("name")
    return type(message).__name__, fields


@pytest.mark.parametrize(
    ("attr", "values"),
    [
        ("position", [(1.0, 2.0, 3.0), (1.0, 2.0, 3.0), (1.0, 2.0, 3.0 + 1e-9), (-4.5, 0.0, 7.25)]),
        ("wxyz", [(0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), np.array([0.6, 0.0, 0.0, 0.8])]),
    ],
)
def test_assign_pose_sends_what_the_public_setter_sends(attr: str, values: list[Any]) -> None:
    with ViserHost() as host:
        ours = host.server.scene.add_frame("/ours", show_axes=False)
        theirs = host.server.scene.add_frame("/theirs", show_axes=False)
        sent_ours, sent_theirs = _recorded(ours), _recorded(theirs)
        for value in values:
            assign_pose(ours, attr, value)
            setattr(theirs, attr, value)
            assert np.array_equal(getattr(ours, attr), getattr(theirs, attr))
        assert len(sent_ours) == len(sent_theirs) >= 2  # repeats and tiny changes sent nothing
        for a, b in zip(sent_ours, sent_theirs, strict=True):
            assert _fields(a) == _fields(b)
            assert all(type(v) is float for v in getattr(a, attr))  # plain floats on the wire


def test_assign_pose_refuses_a_vector_of_the_wrong_length() -> None:
    with ViserHost() as host:
        node = host.server.scene.add_frame("/n", show_axes=False)
        with pytest.raises(ValueError, match="position takes 3 values, got 2"):
            assign_pose(node, "position", (1.0, 2.0))
        assert np.array_equal(node.position, np.zeros(3))
