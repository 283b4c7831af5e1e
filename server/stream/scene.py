"""The 3D view of one participant's trial: a static world built once, and a cheap per-tick
update of the car, the nudge target and every connected client's chase camera.

Per tick (`ParticipantScene.update`) we send, inside one short `atomic()` block so that a client
applies them in the same frame: the car's position and heading, the front wheels' steer angle
(only when it changed visibly), the nudge target (only when it moved), a pose tag and each
client's camera position and look-at point. The pose tag is a hidden scene node whose position
carries (seq, tick, t) of the control that produced this pose: the browser sees it in the same
message batch as the car's pose, so `web/static/js/view.js` can time input-to-pose latency
without a second channel.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from typing import Any

import numpy as np
import viser

from server.sim.vehicle import STEER, YAW, X, Y
from server.stream import meshes
from server.stream.camera import ChaseCamera, ChaseParams

# Node names the browser-side hooks look for (web/static/js/view.js and the injected script).
CAR_NODE = "/car"
TAG_NODE = "/psn_tag"

SKY_TOP = (92, 148, 214)
SKY_HORIZON = (206, 222, 236)
GRASS = (86, 140, 64)
ASPHALT = (58, 60, 64)
LINE_WHITE = (236, 236, 230)
KERB_RED = (200, 36, 36)
BARRIER = (170, 172, 178)
BARRIER_TOP = (40, 90, 200)
CAR_BODY = (214, 40, 40)
CAR_GLASS = (30, 36, 48)
TYRE = (24, 24, 24)
GOAL = (40, 220, 120)
PARKED_COLOURS = ((40, 90, 200), (230, 230, 235), (30, 30, 34), (200, 170, 40), (120, 130, 140))


def _yaw_wxyz(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def _sky_image(height: int = 128) -> np.ndarray:
    """A vertical sky gradient (viser stretches a background image over the viewport)."""
    t = np.linspace(0.0, 1.0, height)[:, None] ** 0.7
    rgb = (1 - t) * np.asarray(SKY_TOP) + t * np.asarray(SKY_HORIZON)
    return np.repeat(rgb[:, None, :], 4, axis=1).astype(np.uint8)


# -- reading task.geometry() ----------------------------------------------------------------


def _field(geometry: Any, *names: str, default: Any = None) -> Any:
    for name in names:
        value = getattr(geometry, name, None)
        if value is not None:
            return value
    return default


def _polylines(value: Any) -> list[np.ndarray]:
    """None, one (N, 2) array, or a sequence of them -> list of (N, 2) arrays."""
    if value is None:
        return []
    if isinstance(value, np.ndarray) and value.ndim == 2:
        return [value]
    return [np.asarray(v, dtype=np.float64) for v in value if len(v) >= 2]


class ParticipantScene:
    """A viser scene for one participant: `ParticipantScene(server, task.geometry())`, then
    `update(state, goal)` every tick."""

    def __init__(
        self,
        server: viser.ViserServer,
        geometry: Any,
        *,
        chase: ChaseParams | None = None,
        show_goal: bool = True,
    ) -> None:
        self.server = server
        self.geometry = geometry
        self.show_goal = show_goal
        self.camera = ChaseCamera(chase)
        length = float(_field(geometry, "car_length", default=4.5))
        width = float(_field(geometry, "car_width", default=1.8))
        self.car_size = (length, width)
        self._last_goal: tuple[float, float] | None = None
        self._last_steer = 0.0
        self._ready_clients: set[int] = set()
        self._last_t: float | None = None
        self._t0 = time.perf_counter()
        with server.atomic():
            self._build_world()
            self._build_car(length, width)
            self._build_goal()
            # Hidden: its position is a (seq, tick, t) tag for the browser, never drawn.
            self.tag = server.scene.add_frame(TAG_NODE, show_axes=False, visible=False)
        start = _field(geometry, "start_pose")
        if start is not None:
            self.place(np.asarray(start, dtype=np.float64))
        server.on_client_disconnect(lambda client: self._ready_clients.discard(client.client_id))

    # -- the static world -------------------------------------------------------------------

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = [p[:, :2] for p in self._all_polylines()]
        if not pts:
            return np.array([-50.0, -50.0]), np.array([50.0, 50.0])
        allp = np.concatenate(pts)
        return allp.min(axis=0), allp.max(axis=0)

    def _all_polylines(self) -> Iterable[np.ndarray]:
        g = self.geometry
        for name in ("road", "road_polygons", "barriers", "lane_lines", "lane_markings", "kerbs"):
            yield from _polylines(getattr(g, name, None))

    def _build_world(self) -> None:
        scene, g = self.server.scene, self.geometry
        scene.set_up_direction("+z")
        scene.set_background_image(_sky_image(), format="png")
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        lo, hi = self._bounds()
        span = float(np.max(hi - lo))
        scene.configure_fog(near=max(60.0, 0.6 * span), far=max(400.0, 2.5 * span),
                            color=SKY_HORIZON)
        # Ground: grass well past the track, just below the road so they never z-fight.
        margin = max(300.0, span)
        ground = np.array([[lo[0] - margin, lo[1] - margin], [hi[0] + margin, lo[1] - margin],
                           [hi[0] + margin, hi[1] + margin], [lo[0] - margin, hi[1] + margin]])
        self._add_mesh("/world/ground", meshes.polygon(ground, z=-0.03), GRASS)

        road = [meshes.polygon(p, z=0.0) for p in _polylines(_field(g, "road", "road_polygons"))]
        self._add_mesh("/world/road", meshes.merge(road), ASPHALT)

        lines = [meshes.ribbon(p, 0.15, z=0.012)
                 for p in _polylines(_field(g, "lane_lines", "lane_markings"))]
        self._add_mesh("/world/lines", meshes.merge(lines), LINE_WHITE)

        reds, whites = [], []
        for p in _polylines(_field(g, "kerbs")):
            red, white = meshes.striped_ribbon(p, 0.9, stripe=1.5, z=0.02)
            reds.append(red)
            whites.append(white)
        self._add_mesh("/world/kerbs_red", meshes.merge(reds), KERB_RED)
        self._add_mesh("/world/kerbs_white", meshes.merge(whites), LINE_WHITE)

        walls = [meshes.wall(p, 0.9, 0.5) for p in _polylines(_field(g, "barriers"))]
        self._add_mesh("/world/barriers", meshes.merge(walls), BARRIER)
        tops = [meshes.ribbon(p, 0.52, z=0.905) for p in _polylines(_field(g, "barriers"))]
        self._add_mesh("/world/barrier_tops", meshes.merge(tops), BARRIER_TOP)

        self._build_boxes()
        self._build_start_line()

    def _build_boxes(self) -> None:
        """Parked cars look like cars; anything else (curbs, obstacles) is a grey block."""
        boxes = _field(self.geometry, "boxes", default=[]) or []
        others = []
        for i, b in enumerate(boxes):
            center = np.asarray(getattr(b, "center", None) if not isinstance(b, dict)
                                else b["center"], dtype=np.float64)
            size = np.asarray(b["size"] if isinstance(b, dict) else b.size, dtype=np.float64)
            yaw = float(b.get("yaw", 0.0) if isinstance(b, dict) else getattr(b, "yaw", 0.0))
            kind = str(b.get("kind", "") if isinstance(b, dict) else getattr(b, "kind", ""))
            if len(size) == 2:
                size = np.array([size[0], size[1], 1.5 if "car" in kind else 0.15])
            if "car" in kind:
                node = f"/world/parked/{i}"
                self.server.scene.add_frame(node, show_axes=False,
                                            position=(center[0], center[1], 0.0),
                                            wxyz=_yaw_wxyz(yaw))
                self._car_body(node, float(size[0]), float(size[1]),
                               PARKED_COLOURS[i % len(PARKED_COLOURS)])
            else:
                others.append(meshes.box(center, size, yaw))
        self._add_mesh("/world/blocks", meshes.merge(others), (150, 150, 150))

    def _build_start_line(self) -> None:
        line = _field(self.geometry, "start_line")
        if line is None:
            return
        a, b = np.asarray(line, dtype=np.float64)[:2, :2]
        along = b - a
        width = float(np.linalg.norm(along))
        u = along / max(width, 1e-9)
        n = np.array([-u[1], u[0]])
        cells = max(int(width / 0.6), 2)
        black, white = [], []
        for i in range(cells):
            for row in range(2):
                c0 = a + u * (i * width / cells) + n * (row - 1) * 0.6
                quad = np.array([c0, c0 + u * width / cells, c0 + u * width / cells + n * 0.6,
                                 c0 + n * 0.6])
                (black if (i + row) % 2 else white).append(meshes.polygon(quad, z=0.015))
        self._add_mesh("/world/start_black", meshes.merge(black), (20, 20, 20))
        self._add_mesh("/world/start_white", meshes.merge(white), LINE_WHITE)

    def _add_mesh(self, name: str, mesh: meshes.Mesh, color: tuple[int, int, int]) -> None:
        vertices, faces = mesh
        if len(faces) == 0:
            return
        self.server.scene.add_mesh_simple(
            name, vertices, faces, color=color, side="double", flat_shading=False,
            cast_shadow=False, receive_shadow=False,
        )

    # -- the car and the nudge target ---------------------------------------------------------

    def _car_body(self, node: str, length: float, width: float,
                  color: tuple[int, int, int]) -> list[Any]:
        """A car from boxes and cylinders, origin at the centre of gravity, +x forward;
        returns the two front wheels' frames (they steer)."""
        scene = self.server.scene
        offset = -0.1  # the body's centre sits slightly behind the CoG (lf 1.2 m, lr 1.4 m)
        scene.add_box(f"{node}/body", color=color, dimensions=(length, width, 0.62),
                      position=(offset, 0.0, 0.58), cast_shadow=False, receive_shadow=False)
        scene.add_box(f"{node}/cabin", color=CAR_GLASS,
                      dimensions=(0.48 * length, 0.86 * width, 0.5),
                      position=(offset - 0.08 * length, 0.0, 1.13), cast_shadow=False,
                      receive_shadow=False)
        scene.add_box(f"{node}/roof", color=color, dimensions=(0.36 * length, 0.8 * width, 0.06),
                      position=(offset - 0.1 * length, 0.0, 1.41), cast_shadow=False,
                      receive_shadow=False)
        for side in (-1, 1):  # tail lights: seen from the chase camera
            scene.add_box(f"{node}/tail{side}", color=(255, 60, 40),
                          dimensions=(0.04, 0.32, 0.12),
                          position=(offset - length / 2, side * 0.32 * width, 0.72),
                          cast_shadow=False, receive_shadow=False)
        front = []
        for name, x in (("front", 1.2), ("rear", -1.4)):
            for side in (-1, 1):
                wheel = f"{node}/{name}{side}"
                frame = scene.add_frame(wheel, show_axes=False,
                                        position=(x, side * (width / 2 - 0.12), 0.34))
                if name == "front":
                    front.append(frame)
                scene.add_cylinder(f"{wheel}/tyre", radius=0.34, height=0.26, color=TYRE,
                                   radial_segments=16, wxyz=(math.sqrt(0.5), math.sqrt(0.5), 0, 0),
                                   cast_shadow=False, receive_shadow=False)
        return front

    def _build_car(self, length: float, width: float) -> None:
        self.car = self.server.scene.add_frame(CAR_NODE, show_axes=False)
        self.front_wheels = self._car_body(CAR_NODE, length, width, CAR_BODY)

    def _build_goal(self) -> None:
        self.goal = self.server.scene.add_frame("/goal", show_axes=False, visible=False)
        self.server.scene.add_cylinder("/goal/disc", radius=1.2, height=0.04, color=GOAL,
                                       opacity=0.55, position=(0.0, 0.0, 0.03),
                                       cast_shadow=False, receive_shadow=False)
        self.server.scene.add_cylinder("/goal/beam", radius=0.12, height=3.0, color=GOAL,
                                       opacity=0.7, position=(0.0, 0.0, 1.5),
                                       cast_shadow=False, receive_shadow=False)

    # -- per tick -------------------------------------------------------------------------------

    def place(self, state: np.ndarray) -> None:
        """Jump the car and every camera to `state` (trial start, seek): no camera lag."""
        self.camera.reset()
        self.update(state, None, dt=0.0)
        position, look_at = self.camera.update(float(state[X]), float(state[Y]),
                                               float(state[YAW]), 0.0)
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at

    def update(
        self,
        state: np.ndarray,
        goal: tuple[float, float] | np.ndarray | None = None,
        *,
        seq: int | None = None,
        tick: int | None = None,
        dt: float = 1.0 / 60.0,
    ) -> None:
        """Publish one tick: `state` is the vehicle state (7,), `goal` the nudge target (x, y)
        or None, `seq` the control message that produced this pose (for latency tags)."""
        x, y, yaw = float(state[X]), float(state[Y]), float(state[YAW])
        steer = float(state[STEER]) if len(state) > STEER else 0.0
        cam_pos, look_at = self.camera.update(x, y, yaw, dt)
        t = time.perf_counter() - self._t0
        server = self.server
        with server.atomic():
            self.car.position = (x, y, 0.0)
            self.car.wxyz = _yaw_wxyz(yaw)
            if abs(steer - self._last_steer) > 0.01:
                self._last_steer = steer
                wxyz = _yaw_wxyz(steer)
                for wheel in self.front_wheels:
                    wheel.wxyz = wxyz
            self._update_goal(goal)
            self.tag.position = (float(-1 if seq is None else seq),
                                 float(-1 if tick is None else tick), t)
            for client in server.get_clients().values():
                cam = client.camera
                if cam.update_timestamp == 0.0:
                    continue  # this client has not reported its camera yet
                if client.client_id not in self._ready_clients:
                    self._ready_clients.add(client.client_id)
                    cam.fov = self.camera.params.fov_rad
                    cam.far = 2000.0
                    cam.up_direction = (0.0, 0.0, 1.0)
                cam.position = cam_pos
                cam.look_at = look_at

    def _update_goal(self, goal: tuple[float, float] | np.ndarray | None) -> None:
        if goal is None or not self.show_goal:
            self.goal.visible = False
            self._last_goal = None
            return
        g = (float(goal[0]), float(goal[1]))
        if self._last_goal is None or math.dist(g, self._last_goal) > 0.01:
            self.goal.position = (g[0], g[1], 0.0)
            self._last_goal = g
        self.goal.visible = True
