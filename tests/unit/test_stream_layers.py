"""The flat layers of the 3D view (ground, road, markings, kerbs, start line): far enough apart
for a depth buffer to order them, and cut into pieces small enough for a rasterizer to
interpolate their depth (server/stream/scene.py; the browser check is
tests/browser/test_stream_view.py::test_road_stays_under_*)."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim import make_task
from server.stream import meshes
from server.stream import scene as S
from server.stream.camera import ChaseParams
from server.stream.viser_host import ViserHost

HEIGHT = ChaseParams().height_m


def _mesh(scene: S.ParticipantScene, name: str) -> tuple[np.ndarray, np.ndarray]:
    handle = scene.server.scene._handle_from_node_name[name]  # inspect the tree
    return np.asarray(handle.vertices), np.asarray(handle.faces)


def _longest_edge(v: np.ndarray, f: np.ndarray) -> float:
    tri = v[f][:, :, :2].astype(np.float64)
    return float(
        max(
            np.linalg.norm(tri[:, a] - tri[:, b], axis=1).max() for a, b in ((0, 1), (1, 2), (2, 0))
        )
    )


def test_depth_gap_is_one_step_of_the_buffer() -> None:
    # At view depth z a b-bit step spans 2^-b (f - n) z^2 / (f n) m; two layers `gap` apart,
    # seen from `height` above, are z * gap / height apart there.
    z, gap = 300.0, S.depth_gap(300.0, height=HEIGHT, bits=24, steps=1.0)
    step = 2.0**-24 * (S.FAR_M - S.NEAR_M) * z**2 / (S.FAR_M * S.NEAR_M)
    assert z * gap / HEIGHT == pytest.approx(step)
    # 16 bits need 256 times the gap of 24; twice the distance, twice the gap.
    assert S.depth_gap(z, height=HEIGHT, bits=16) == pytest.approx(
        256 * S.depth_gap(z, height=HEIGHT, bits=24)
    )
    assert S.depth_gap(2 * z, height=HEIGHT, bits=24) == pytest.approx(
        2 * S.depth_gap(z, height=HEIGHT, bits=24)
    )


@pytest.mark.parametrize("kind", ["racing", "parking"])
def test_layers_are_resolved_out_to_the_fog(kind: str) -> None:
    geometry = make_task(kind).geometry()
    far = S.fog_far(geometry)
    with ViserHost() as host:
        scene = S.ParticipantScene(host.server, geometry)
        # Grass under the road: a 16-bit buffer (WebGL's minimum) orders them to the fog's end.
        assert -scene.ground_z >= S.depth_gap(far, height=HEIGHT, bits=16) > 0.1
        assert -scene.ground_z < 0.5
        v, _ = _mesh(scene, "/world/ground")
        assert np.allclose(v[:, 2], scene.ground_z)
    # Markings, spot, start line, kerbs: one step apart, resolved by 24 bits to the fog's end.
    layers = [0.0, S.MARKING_Z, S.SPOT_Z, S.START_Z, S.KERB_Z]
    assert np.allclose(np.diff(layers), S.DECAL_STEP)
    assert S.DECAL_STEP >= 4 * S.depth_gap(far, height=HEIGHT, bits=24)


@pytest.mark.parametrize("kind", ["racing", "parking"])
def test_flat_surfaces_come_in_small_pieces(kind: str) -> None:
    """The ground used to be two triangles about 3 km across; the parking street's road two
    135 m long."""
    with ViserHost() as host:
        scene = S.ParticipantScene(host.server, make_task(kind).geometry())
        v, f = _mesh(scene, "/world/ground")
        assert _longest_edge(v, f) <= S.GROUND_CELL_M * np.sqrt(2) + 1e-3
        v, f = _mesh(scene, "/world/road")
        road = make_task(kind).geometry().road_strips[0]
        width = float(np.linalg.norm(np.asarray(road[0]) - np.asarray(road[1]), axis=1).max())
        assert _longest_edge(v, f) <= np.hypot(S.ROAD_PIECE_M, width) + 1e-3
        # The ground reaches past the world on every side.
        xmin, ymin, xmax, ymax = make_task(kind).geometry().bounds
        g, _ = _mesh(scene, "/world/ground")
        assert g[:, 0].min() < xmin - 300 and g[:, 0].max() > xmax + 300
        assert g[:, 1].min() < ymin - 300 and g[:, 1].max() > ymax + 300


def test_barriers_stand_on_the_grass() -> None:
    with ViserHost() as host:
        scene = S.ParticipantScene(host.server, make_task("racing").geometry())
        v, _ = _mesh(scene, "/world/barriers")
        assert v[:, 2].min() == pytest.approx(scene.ground_z)


def test_grid_tiles_the_rectangle() -> None:
    v, f = meshes.grid((-10.0, 0.0), (95.0, 40.0), 25.0, z=-0.2)
    tri = v[f][:, :, :2].astype(np.float64)
    a, b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    assert np.all(cross > 0)  # counter-clockwise seen from above
    assert 0.5 * cross.sum() == pytest.approx(105.0 * 40.0)
    assert len(f) == 2 * 5 * 2 and np.allclose(v[:, 2], -0.2)


def test_strip_subdivides_long_pieces_and_keeps_stations_paired() -> None:
    left = np.array([[0.0, 5.0], [30.0, 5.0], [31.0, 5.0]])
    right = np.array([[0.0, 0.0], [30.0, 0.0], [31.0, 0.0]])
    v, f = meshes.strip(left, right, max_len=10.0)
    lft, rgt = v[0::2, :2], v[1::2, :2]
    assert np.allclose(lft[:, 0], [0, 10, 20, 30, 31]) and np.allclose(lft[:, 1], 5.0)
    assert np.allclose(rgt[:, 0], lft[:, 0]) and np.allclose(rgt[:, 1], 0.0)
    assert len(f) == 2 * 4
    v0, f0 = meshes.strip(left, right)  # without max_len: the stations as given
    assert len(v0) == 6 and len(f0) == 4
