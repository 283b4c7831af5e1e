"""The participant scene on a real viser server: the world from the real task geometry, and
what one tick changes (world transform, car heading, goal marker, pose and seq tags)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from server.sim import make_task
from server.stream import meshes
from server.stream.camera import ChaseCamera
from server.stream.scene import ParticipantScene
from server.stream.viser_host import LOOPBACK, ViserHost


@pytest.fixture(scope="module")
def racing() -> Iterator[ParticipantScene]:
    host = ViserHost()
    yield ParticipantScene(host.server, make_task("racing").geometry())
    host.stop()


def _rot(wxyz: np.ndarray) -> float:
    return 2.0 * math.atan2(wxyz[3], wxyz[0])


def _world_to_view(scene: ParticipantScene, xy: tuple[float, float]) -> np.ndarray:
    """Where a world point appears in the chase frame, given the world node's transform."""
    a = _rot(scene.world.wxyz)
    c, s = math.cos(a), math.sin(a)
    p = scene.world.position
    return np.array([c * xy[0] - s * xy[1] + p[0], s * xy[0] + c * xy[1] + p[1]])


def test_host_is_local_only_and_never_shares() -> None:
    with ViserHost() as host:
        assert host.server.get_host() == LOOPBACK
        assert host.port > 0
        assert host.server.request_share_url() is None


def test_world_is_built_from_the_geometry(racing: ParticipantScene) -> None:
    names = set(racing.server.scene._handle_from_node_name)  # inspect the tree
    for node in (
        "/world/ground",
        "/world/road",
        "/world/barriers",
        "/world/kerbs_red",
        "/world/start_white",
        "/car/body",
        "/world/goal",
        "/psn_pose",
        "/psn_tag",
    ):
        assert node in names, node


def test_tick_puts_the_car_at_the_chase_origin(racing: ParticipantScene) -> None:
    state = np.array([120.0, -3.0, 0.4, 30.0, 0.0, 0.0, 0.05])
    racing.place(state)
    assert np.allclose(_world_to_view(racing, (120.0, -3.0)), 0.0, atol=1e-6)
    assert abs(_rot(racing.car.wxyz)) < 1e-9  # placed: the camera is right behind the car
    # A point 10 m ahead of the car is straight ahead in the view.
    ahead = (120.0 + 10 * math.cos(0.4), -3.0 + 10 * math.sin(0.4))
    assert np.allclose(_world_to_view(racing, ahead), (10.0, 0.0), atol=1e-6)
    assert np.allclose(racing.pose_tag.position, (120.0, -3.0, 0.4))


def test_camera_heading_lags_and_catches_up(racing: ParticipantScene) -> None:
    racing.place(np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0]))
    turned = np.array([0.0, 0.0, 0.5, 20.0, 0.0, 0.0, 0.0])
    racing.update(turned)
    first = _rot(racing.car.wxyz)  # car heading relative to the camera
    assert 0.3 < first < 0.5  # the camera has only started to turn
    for _ in range(120):
        racing.update(turned)
    assert abs(_rot(racing.car.wxyz)) < 0.01  # two seconds later it is behind the car again


def test_goal_marker_and_tags(racing: ParticipantScene) -> None:
    state = np.array([5.0, 1.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    racing.update(state, goal=(40.0, 2.0), seq=77, tick=1234)
    assert racing.goal.visible
    assert np.allclose(racing.goal.position[:2], (40.0, 2.0))
    assert racing.tag.position[0] == 77 and racing.tag.position[1] == 1234
    racing.update(state, goal=None, seq=78, tick=1235)
    assert not racing.goal.visible
    assert racing.tag.position[0] == 78


def test_goal_hidden_when_the_protocol_does_not_show_it() -> None:
    with ViserHost() as host:
        scene = ParticipantScene(host.server, make_task("racing").geometry(), show_goal=False)
        scene.update(np.zeros(7), goal=(1.0, 2.0))
        assert not scene.goal.visible


def test_world_transform_is_the_inverse_chase_frame() -> None:
    for x, y, yaw in ((0.0, 0.0, 0.0), (300.0, -40.0, 2.5), (-7.0, 9.0, -3.0)):
        pos, wxyz = ChaseCamera.world_transform(x, y, yaw)
        a = _rot(wxyz)
        assert math.isclose(a, -yaw, abs_tol=1e-9)
        c, s = math.cos(a), math.sin(a)
        assert np.allclose((c * x - s * y + pos[0], s * x + c * y + pos[1]), 0.0, atol=1e-9)


def test_polygon_triangulation_covers_the_polygon() -> None:
    # An L-shape (concave): the triangles' area must equal the polygon's (3 + 2 m^2).
    L = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]], dtype=float)
    v, f = meshes.polygon(L)
    tri = v[f][:, :, :2]
    a, b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
    assert len(f) == 4 and math.isclose(area, 5.0, rel_tol=1e-6)
    with pytest.raises(ValueError):
        meshes.polygon([[0, 0], [1, 1]])


def test_ribbon_keeps_its_width_through_a_corner() -> None:
    v, f = meshes.ribbon([[0, 0], [10, 0], [10, 10]], width=2.0)
    left, right = v[0::2, :2], v[1::2, :2]
    assert np.allclose(np.linalg.norm(left - right, axis=1)[[0, 2]], 2.0)
    assert np.allclose(left[1], (9.0, 1.0)) and np.allclose(right[1], (11.0, -1.0))  # mitred
    red, white = meshes.striped_ribbon([[0, 0], [10, 0]], 1.0, 1.0, z=0.0)
    assert len(red[1]) == len(white[1]) == 10  # ten 1 m stripes, alternating


def test_replay_plays_pauses_seeks_and_changes_speed(racing: ParticipantScene) -> None:
    from server.stream.replay import Replay

    t = np.arange(0, 601) / 60.0  # ten seconds along +x at 10 m/s, goal from second 5
    goal_x = np.where(t >= 5.0, 100.0, np.nan)
    samples = {
        "t": t,
        "x": 10.0 * t,
        "y": np.zeros_like(t),
        "yaw": np.zeros_like(t),
        "goal_x": goal_x,
        "goal_y": np.zeros_like(t),
    }
    replay = Replay(racing, samples)
    assert replay.duration == pytest.approx(10.0)
    assert np.allclose(racing.pose_tag.position, (0.0, 0.0, 0.0))
    replay.advance(1.0)  # paused: nothing moves
    assert replay.t == 0.0
    replay.play()
    replay.advance(1.0)
    assert racing.pose_tag.position[0] == pytest.approx(10.0)
    replay.set_speed(4.0)
    replay.advance(0.5)
    assert replay.t == pytest.approx(3.0) and racing.pose_tag.position[0] == pytest.approx(30.0)
    assert not racing.goal.visible
    replay.seek(7.25)  # between ticks: interpolated
    assert racing.pose_tag.position[0] == pytest.approx(72.5)
    assert racing.goal.visible
    replay.advance(10.0)  # runs off the end: stops there
    assert replay.t == pytest.approx(10.0) and not replay.playing
    replay.seek(-3.0)
    assert replay.t == 0.0
    with pytest.raises(ValueError):
        replay.set_speed(0.0)
    with pytest.raises(ValueError):
        Replay(racing, {"t": [0.0, 1.0], "x": [0, 1], "y": [0, 0]})  # no yaw column
