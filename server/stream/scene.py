"""The 3D view of one participant's trial: a static world built once, and a cheap per-tick
update of the car, the nudge target and the chase camera.

The chase camera moves the world rather than each client's camera (see `camera.py`): every
tick sends one frame (`pose_frames.PoseFrames`, straight to each viewer's socket) with the world
node's transform, the car's heading relative to the camera, the front wheels' steer angle and
two hidden nodes: `/psn_pose` (x, y, yaw of the car in world coordinates) and `/psn_tag` (seq,
tick, t: the control message that produced this pose, the tick, and the server's wall-clock time
of publication in epoch seconds). The browser reads both from the same frame as the pose it
draws, so `web/static/js/view.js` can time input-to-pose latency without a second channel. The
nudge target, which moves a few times a second, goes through viser's own message buffer.

Flat layers (ground, road, markings, kerbs, start line) are stacked at heights that a depth
buffer tells apart wherever the view shows them (`depth_gap`), and no flat triangle is large:
the ground was two triangles kilometres wide, and software WebGL (SwiftShader) interpolated
their depth under the camera so badly at some canvas sizes that the grass, 5 cm down, covered
the whole road (10 of 80 frames of a sweep over poses and canvas sizes).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import viser

from server.sim.geometry import WorldGeometry
from server.sim.vehicle import STEER, YAW, X, Y
from server.stream import meshes, png
from server.stream.camera import ChaseCamera, ChaseParams, wrap
from server.stream.pose_frames import PoseFrames
from server.stream.viser_adapter import BackgroundImageMessage, queue_message

# Node names the browser-side hooks look for (web/static/js/view.js and the injected script).
CAR_NODE = "/car"
WORLD_NODE = "/world"
POSE_NODE = "/psn_pose"
TAG_NODE = "/psn_tag"

SKY_TOP = (92, 148, 214)
SKY_HORIZON = (206, 222, 236)
GRASS = (62, 112, 46)
ASPHALT = (52, 54, 58)
LINE_WHITE = (236, 236, 230)
LINE_YELLOW = (236, 196, 40)
KERB_RED = (200, 36, 36)
BARRIER = (128, 130, 136)
BARRIER_TOP = (40, 90, 200)
CAR_BODY = (214, 40, 40)
CAR_GLASS = (30, 36, 48)
TYRE = (24, 24, 24)
GOAL = (40, 220, 120)
MARKING_COLOURS = {"white": LINE_WHITE, "yellow": LINE_YELLOW, "grey": (150, 152, 156)}
BLOCK_COLOURS = {"curb": (190, 188, 180), "barrier": (170, 172, 178), "building": (176, 150, 130)}
PARKED_COLOURS = ((40, 90, 200), (230, 230, 235), (30, 30, 34), (200, 170, 40), (120, 130, 140))


# The clients' camera planes [m]. Nothing comes nearer the chase camera than half a metre;
# viser's default 0.01 m near plane wasted the depth buffer's precision on the first centimetres.
NEAR_M = 0.5
FAR_M = 2000.0
# Heights of the flat layers above the road surface (z = 0) [m]: one DECAL_STEP apart, which
# a 24-bit depth buffer resolves out to the fog's end (`depth_gap`, tested).
DECAL_STEP = 0.01
MARKING_Z = 1 * DECAL_STEP  # lane lines
SPOT_Z = 2 * DECAL_STEP  # the parking spot's outline, over lane lines
START_Z = 3 * DECAL_STEP  # the chequered start line, over lane lines
KERB_Z = 4 * DECAL_STEP
# Flat surfaces come in pieces no larger than these [m]: the road along its length, the ground
# in squares (a 50 m grid held with the grass 1 cm under the road where one 2.8 km quad lost it
# at 5 cm).
ROAD_PIECE_M = 10.0
GROUND_CELL_M = 50.0


def depth_gap(
    distance: float,
    *,
    height: float,
    bits: int,
    near: float = NEAR_M,
    far: float = FAR_M,
    steps: float = 2.0,
) -> float:
    """The vertical gap [m] between two horizontal layers, seen from a camera `height` metres
    above the upper one, that a fixed-point depth buffer of `bits` bits resolves by `steps`
    steps out to view depth `distance`.

    The stored depth (standard or reversed) of view depth z changes at f n / ((f - n) z^2) per
    metre, so one step of 2^-bits spans 2^-bits (f - n) z^2 / (f n) metres there; along one
    pixel's ray the two layers lie at view depths z and z (height + gap) / height, z gap / height
    apart (view depth scales with the drop below the camera). Growing with z, it is largest at
    the farthest visible point."""
    return steps * 2.0**-bits * (far - near) * distance * height / (far * near)


def _extent(geometry: WorldGeometry) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of the world; from the road when the bounds are not filled in."""
    xmin, ymin, xmax, ymax = geometry.bounds
    if xmax <= xmin or ymax <= ymin:
        pts = np.concatenate([np.concatenate(s) for s in geometry.road_strips])
        (xmin, ymin), (xmax, ymax) = pts.min(axis=0), pts.max(axis=0)
    return float(xmin), float(ymin), float(xmax), float(ymax)


def _span(geometry: WorldGeometry) -> float:
    xmin, ymin, xmax, ymax = _extent(geometry)
    return max(xmax - xmin, ymax - ymin, 50.0)


def fog_far(geometry: WorldGeometry) -> float:
    """Where the fog hides everything [m]: past it, layers need not be told apart."""
    return max(600.0, 1.2 * _span(geometry))


def _yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def _sky_image(height: int = 128) -> np.ndarray:
    """A vertical sky gradient (viser stretches a background image over the viewport)."""
    t = np.linspace(0.0, 1.0, height)[:, None] ** 0.7
    rgb = (1 - t) * np.asarray(SKY_TOP) + t * np.asarray(SKY_HORIZON)
    return np.repeat(rgb[:, None, :], 4, axis=1).astype(np.uint8)


def _closed(points: np.ndarray, closed: bool) -> np.ndarray:
    """A polyline with its first point repeated at the end when it is a loop."""
    p = np.asarray(points, dtype=np.float64)[:, :2]
    return np.vstack((p, p[:1])) if closed and not meshes.is_closed(p) else p


class ParticipantScene:
    """A viser scene for one participant: `ParticipantScene(server, task.geometry())`, then
    `update(state, goal)` every tick."""

    def __init__(
        self,
        server: viser.ViserServer,
        geometry: WorldGeometry,
        *,
        chase: ChaseParams | None = None,
        show_goal: bool = True,
    ) -> None:
        self.server = server
        self.geometry = geometry
        self.show_goal = show_goal
        self.camera = ChaseCamera(chase)
        length, width = float(geometry.car_length), float(geometry.car_width)
        self.car_size = (length, width)
        self._last_goal: tuple[float, float] | None = None
        self.frames = PoseFrames(server)
        p = self.camera.params
        # Every client's camera stays put in the chase frame; set before any client connects.
        server.initial_camera.position = p.camera_position()
        server.initial_camera.look_at = p.camera_look_at()
        server.initial_camera.up = (0.0, 0.0, 1.0)
        server.initial_camera.fov = p.fov_rad
        server.initial_camera.far = FAR_M
        server.initial_camera.near = NEAR_M
        # The grass lies this far under the road: resolved by a 16-bit depth buffer (WebGL's
        # minimum) out to the fog's end, about 0.23 m on the circuit. Nothing else lies between.
        self.ground_z = -depth_gap(fog_far(geometry), height=p.height_m, bits=16)
        with server.atomic():
            self.world = server.scene.add_frame(WORLD_NODE, show_axes=False)
            self._build_world()
            self._build_car(length, width)
            self._build_goal()
            # Hidden, never drawn: read by the browser (see the module docstring).
            self.pose_tag = server.scene.add_frame(POSE_NODE, show_axes=False, visible=False)
            self.tag = server.scene.add_frame(TAG_NODE, show_axes=False, visible=False)

    # -- the static world -------------------------------------------------------------------

    def _build_world(self) -> None:
        scene, g = self.server.scene, self.geometry
        scene.set_up_direction("+z")
        # what set_background_image(_sky_image(), format="png") queues, encoded by our PNG
        # encoder: viser's would import imageio and Pillow in every worker
        queue_message(
            scene,
            BackgroundImageMessage(
                format="png", rgb_data=png.encode_rgb(_sky_image()), depth_data=None
            ),
        )
        # No environment map: image-based lighting per pixel about doubles the frame time of a
        # software-rendered view (figures: docs/performance.md), and a frame that takes long
        # delays every pose the view receives. A hemisphere light gives the fill.
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        scene.configure_environment_map(hdri=None)
        scene.add_light_hemisphere(
            "/fill", sky_color=(235, 242, 255), ground_color=(150, 145, 130), intensity=1.6
        )
        scene.configure_fog(near=120.0, far=fog_far(g), color=SKY_HORIZON)
        # Ground: grass well past the world, in squares.
        xmin, ymin, xmax, ymax = _extent(g)
        m = max(400.0, _span(g))
        ground = meshes.grid(
            (xmin - m, ymin - m), (xmax + m, ymax + m), GROUND_CELL_M, z=self.ground_z
        )
        self._add_mesh("/world/ground", ground, GRASS)

        road = [
            meshes.strip(
                _closed(left, g.road_closed), _closed(right, g.road_closed), max_len=ROAD_PIECE_M
            )
            for left, right in g.road_strips
        ]
        self._add_mesh("/world/road", meshes.merge(road), ASPHALT)
        if g.road_closed:  # a circuit: red-and-white kerbs along both edges
            reds, whites = [], []
            for left, right in g.road_strips:
                for edge in (left, right):
                    red, white = meshes.striped_ribbon(_closed(edge, True), 0.8, 2.0, z=KERB_Z)
                    reds.append(red)
                    whites.append(white)
            self._add_mesh("/world/kerbs_red", meshes.merge(reds), KERB_RED)
            self._add_mesh("/world/kerbs_white", meshes.merge(whites), LINE_WHITE)

        by_colour: dict[tuple[int, int, int], list[meshes.Mesh]] = {}
        for mk in g.markings:
            colour = MARKING_COLOURS.get(mk.color, LINE_WHITE)
            if mk.dashed:
                line, _gap = meshes.striped_ribbon(mk.points, mk.width, 3.0, z=MARKING_Z)
            else:
                line = meshes.ribbon(mk.points, mk.width, z=MARKING_Z)
            by_colour.setdefault(colour, []).append(line)
        for i, (colour, lines) in enumerate(by_colour.items()):
            self._add_mesh(f"/world/markings{i}", meshes.merge(lines), colour)

        walls, tops = [], []
        for b in g.barriers:
            p = _closed(b.points, b.closed)
            # The inner face follows the polyline; the wall's body lies on the outward side.
            walls.append(
                meshes.wall(
                    p,
                    b.height,
                    b.thickness,
                    shift=b.outward * b.thickness / 2,
                    bottom=self.ground_z,
                )
            )
            # A coloured rail on the wall's top face (the camera is ~2 m above it: in reach).
            tops.append(meshes.ribbon(p, 0.3, z=b.height + DECAL_STEP))
        self._add_mesh("/world/barriers", meshes.merge(walls), BARRIER)
        self._add_mesh("/world/barrier_tops", meshes.merge(tops), BARRIER_TOP)

        self._build_boxes()
        if g.road_closed:  # a circuit's start/finish line; a parking street has none to show
            self._build_start_line()
        if g.target is not None:  # the parking spot: painted outline on the road
            c = g.target.corners()
            outline = np.vstack((c, c[:1]))
            self._add_mesh("/world/spot", meshes.ribbon(outline, 0.15, z=SPOT_Z), LINE_WHITE)

    def _build_boxes(self) -> None:
        """Parked cars look like cars; curbs, barriers and buildings are plain blocks."""
        blocks: dict[tuple[int, int, int], list[meshes.Mesh]] = {}
        for i, b in enumerate(self.geometry.boxes):
            if b.kind == "parked_car":
                node = f"/world/parked/{i}"
                self.server.scene.add_frame(
                    node, show_axes=False, position=(b.x, b.y, 0.0), wxyz=_yaw_wxyz(b.yaw)
                )
                self._car_body(node, b.length, b.width, PARKED_COLOURS[i % len(PARKED_COLOURS)])
            else:
                colour = BLOCK_COLOURS.get(b.kind, BARRIER)
                blocks.setdefault(colour, []).append(
                    meshes.box(
                        (b.x, b.y), (b.length, b.width, b.height), b.yaw, bottom=self.ground_z
                    )
                )
        for i, (colour, parts) in enumerate(blocks.items()):
            self._add_mesh(f"/world/blocks{i}", meshes.merge(parts), colour)

    def _build_start_line(self) -> None:
        a, b = np.asarray(self.geometry.start_line, dtype=np.float64)[:2, :2]
        along = b - a
        width = float(np.linalg.norm(along))
        if width < 1e-6:
            return
        u = along / width
        n = np.array([-u[1], u[0]])
        cells = max(int(width / 0.75), 2)
        step = width / cells
        black: list[meshes.Mesh] = []
        white: list[meshes.Mesh] = []
        for i in range(cells):
            for row in (-1, 0):
                c0 = a + u * (i * step) + n * (row * 0.75)
                quad = np.array([c0, c0 + u * step, c0 + u * step + n * 0.75, c0 + n * 0.75])
                (black if (i + row) % 2 else white).append(meshes.polygon(quad, z=START_Z))
        self._add_mesh("/world/start_black", meshes.merge(black), (20, 20, 20))
        self._add_mesh("/world/start_white", meshes.merge(white), LINE_WHITE)

    def _add_mesh(self, name: str, mesh: meshes.Mesh, color: tuple[int, int, int]) -> None:
        vertices, faces = mesh
        if len(faces) == 0:
            return
        self.server.scene.add_mesh_simple(
            name,
            vertices,
            faces,
            color=color,
            side="double",
            flat_shading=False,
            cast_shadow=False,
            receive_shadow=False,
        )

    # -- the car and the nudge target ---------------------------------------------------------

    def _car_body(
        self, node: str, length: float, width: float, color: tuple[int, int, int]
    ) -> list[Any]:
        """A car from boxes and cylinders, origin at the centre of gravity, +x forward;
        returns the two front wheels' frames (they steer)."""
        scene = self.server.scene
        offset = -0.1  # the body's centre sits slightly behind the CoG (lf 1.2 m, lr 1.4 m)
        scene.add_box(
            f"{node}/body",
            color=color,
            dimensions=(length, width, 0.6),
            position=(offset, 0.0, 0.66),
            cast_shadow=False,
            receive_shadow=False,
        )
        scene.add_box(
            f"{node}/cabin",
            color=CAR_GLASS,
            dimensions=(0.48 * length, 0.86 * width, 0.5),
            position=(offset - 0.08 * length, 0.0, 1.21),
            cast_shadow=False,
            receive_shadow=False,
        )
        scene.add_box(
            f"{node}/roof",
            color=color,
            dimensions=(0.36 * length, 0.8 * width, 0.06),
            position=(offset - 0.1 * length, 0.0, 1.49),
            cast_shadow=False,
            receive_shadow=False,
        )
        for side in (-1, 1):  # tail lights: seen from the chase camera
            scene.add_box(
                f"{node}/tail{side}",
                color=(255, 60, 40),
                dimensions=(0.04, 0.32, 0.12),
                position=(offset - length / 2, side * 0.32 * width, 0.8),
                cast_shadow=False,
                receive_shadow=False,
            )
        front = []
        for name, x in (("front", 1.2), ("rear", -1.4)):
            for side in (-1, 1):
                wheel = f"{node}/{name}{side}"
                frame = scene.add_frame(
                    wheel, show_axes=False, position=(x, side * (width / 2 - 0.06), 0.34)
                )
                if name == "front":
                    front.append(frame)
                scene.add_cylinder(
                    f"{wheel}/tyre",
                    radius=0.34,
                    height=0.26,
                    color=TYRE,
                    radial_segments=16,
                    wxyz=(math.sqrt(0.5), math.sqrt(0.5), 0, 0),
                    cast_shadow=False,
                    receive_shadow=False,
                )
        return front

    def _build_car(self, length: float, width: float) -> None:
        self.car = self.server.scene.add_frame(CAR_NODE, show_axes=False)
        self.front_wheels = self._car_body(CAR_NODE, length, width, CAR_BODY)

    def _build_goal(self) -> None:
        self.goal = self.server.scene.add_frame("/world/goal", show_axes=False, visible=False)
        self.server.scene.add_cylinder(
            "/world/goal/disc",
            radius=1.2,
            height=0.04,
            color=GOAL,
            opacity=0.55,
            position=(0.0, 0.0, KERB_Z + 0.03),
            cast_shadow=False,
            receive_shadow=False,
        )
        self.server.scene.add_cylinder(
            "/world/goal/beam",
            radius=0.12,
            height=3.0,
            color=GOAL,
            opacity=0.7,
            position=(0.0, 0.0, 1.5),
            cast_shadow=False,
            receive_shadow=False,
        )

    # -- per tick -------------------------------------------------------------------------------

    def place(self, state: np.ndarray) -> None:
        """Jump the car and the camera to `state` (trial start, seek): no camera lag."""
        self.camera.reset()
        self.update(state, None, dt=0.0)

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
        cam_yaw = self.camera.update(yaw, dt)
        world_position, world_wxyz = ChaseCamera.world_transform(x, y, cam_yaw)
        t = time.time()  # wall clock: the browser's receipt time is on the same (epoch) clock
        wheels = _yaw_wxyz(steer)  # every frame carries the whole pose, the wheels' too
        tag = (float(-1 if seq is None else seq), float(-1 if tick is None else tick), t)
        self.frames.publish(
            (
                (self.world, "position", world_position),
                (self.world, "wxyz", world_wxyz),
                (self.car, "wxyz", _yaw_wxyz(wrap(yaw - cam_yaw))),
                *((wheel, "wxyz", wheels) for wheel in self.front_wheels),
                (self.pose_tag, "position", (x, y, yaw)),
                (self.tag, "position", tag),
            )
        )
        self._update_goal(goal)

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
