"""`stream.png` writes PNGs that a standard decoder (Pillow, test-only here) reads back pixel for
pixel, and the scene's sky is the background message viser's own setter would queue."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from PIL import Image
from viser import _messages as viser_messages

from server.sim import make_task
from server.stream import png
from server.stream.scene import ParticipantScene, _sky_image
from server.stream.viser_host import ViserHost


def _decoded(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as im:
        assert (im.format, im.mode) == ("PNG", "RGB")
        return np.asarray(im)


@pytest.mark.parametrize("shape", [(1, 1, 3), (128, 4, 3), (37, 53, 3)])
def test_a_png_decodes_to_the_image_it_encodes(shape: tuple[int, int, int]) -> None:
    image = np.random.default_rng(sum(shape)).integers(0, 256, shape, dtype=np.uint8)
    assert np.array_equal(_decoded(png.encode_rgb(image)), image)


@pytest.mark.parametrize(
    "bad", [np.zeros((4, 4, 4), np.uint8), np.zeros((4, 4, 3), np.float32), np.zeros((4, 4))]
)
def test_anything_but_an_rgb_uint8_image_is_refused(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="uint8"):
        png.encode_rgb(bad)


def test_the_scene_queues_the_sky_as_viser_would() -> None:
    with ViserHost() as host:
        api = host.server.scene
        queue, seen = api._websock_interface.queue_message, []

        def record(message: Any) -> None:
            seen.append(message)
            queue(message)

        api._websock_interface.queue_message = record  # type: ignore[method-assign]
        ParticipantScene(host.server, make_task("racing").geometry())
        ours = [m for m in seen if isinstance(m, viser_messages.BackgroundImageMessage)]
        seen.clear()
        api.set_background_image(_sky_image(), format="png")
        (theirs,) = seen
    (mine,) = ours
    assert (mine.format, mine.depth_data) == (theirs.format, theirs.depth_data) == ("png", None)
    assert np.array_equal(_decoded(mine.rgb_data), _decoded(theirs.rgb_data))
    assert np.array_equal(_decoded(mine.rgb_data), _sky_image())
