"""The pybullet world (DIRECT mode): ground, barriers, curbs, parked cars and the ego car's body.

pybullet owns the world, not the vehicle: each tick the ego body is placed at the vehicle model's
pose and pybullet answers with contacts (penetration depth and normal) and ray casts. Barriers are
boxes, one per polyline segment, grouped 16 to a compound body (`createCollisionShapeArray`
silently keeps only 16 children). Contacts come from `getClosestPoints` between the ego body and
the few obstacle bodies whose bounding box is near the car: `performCollisionDetection` visits
every body, and on a long walled circuit that alone would cap the tick rate (figures:
docs/performance.md). The ego body has mass > 0 (two static bodies produce no contact points) and
`deterministicOverlappingPairs=1` makes contact order reproducible. The world is never rendered
(viser draws the scene from the geometry in the browser), so its client unloads pybullet's
TinyRenderer, which would otherwise build a mesh of every collision box (~12 MB for the circuit's
barriers).

A world can be built ahead and kept (`keep`, in the participant workers' fork server): each forked
worker then takes it (`open_world`) from pages it shares with the fork server and every other
worker instead of building its own copy, about 33 MB for the racing circuit (a DIRECT client's
buffers and 3,200 barrier boxes). The static bodies are only read afterwards, so their pages stay
shared; figures: docs/performance.md ("Worker memory")."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from server.sim.geometry import Barrier, WorldGeometry

SEGMENT_OVERLAP = 0.15  # each barrier box extends this far past its segment ends [m]
EGO_LIFT = 0.05  # the ego body floats this far above the ground [m]
MAX_CHILDREN = 16  # createCollisionShapeArray keeps no more
CONTACT_SLOP = 0.3  # a contact lasts until the car is this far clear (no bounce flicker) [m]
GRID_CELL = 10.0  # broad-phase cell size [m]
PARKED = (0.0, 0.0, 50.0)  # the ego body's place before the first query: clear of every ray
COLLISION_HEIGHT = 4.0  # every obstacle collides as this tall: the world is planar, and a low
# curb must push the car sideways, never report a (shallower) vertical penetration


@dataclass(frozen=True)
class Contact:
    """One contact of the ego body: unit normal (x, y) pointing out of the obstacle towards the
    car, penetration depth [m] (>= 0), and the obstacle's body id."""

    normal: tuple[float, float]
    depth: float  # penetration [m]; negative: a gap smaller than CONTACT_SLOP
    body: int


def _unload_renderer(cid: int) -> None:
    """Unload the client's TinyRenderer plugin (loadPlugin of a loaded name returns its id)."""
    plugin = p.loadPlugin("tinyRendererPlugin", physicsClientId=cid)
    if plugin >= 0:
        p.unloadPlugin(plugin, physicsClientId=cid)


class World:
    """A pybullet DIRECT client holding one task's static world and the ego body."""

    def __init__(self, geometry: WorldGeometry) -> None:
        self.geometry = geometry
        self.cid = p.connect(p.DIRECT)
        c = self.cid
        _unload_renderer(c)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.ground = p.createMultiBody(0, plane, physicsClientId=c)
        self.obstacles: set[int] = set()
        self._aabbs: list[tuple[float, float, float, float]] = []
        self._bodies: list[int] = []
        for barrier in geometry.barriers:
            self._add_barrier(barrier)
        for box in geometry.boxes:
            self._add_boxes(
                [(box.x, box.y, box.yaw, [box.length / 2, box.width / 2, box.height / 2])]
            )
        self.reach = float(np.hypot(geometry.car_length, geometry.car_width) / 2 + CONTACT_SLOP)
        # uniform grid: cell -> obstacle bodies whose box, grown by the car's reach, touches it
        grid: dict[tuple[int, int], list[int]] = {}
        for (x0, y0, x1, y1), body in zip(self._aabbs, self._bodies, strict=True):
            for i in range(
                int(np.floor((x0 - self.reach) / GRID_CELL)),
                int(np.floor((x1 + self.reach) / GRID_CELL)) + 1,
            ):
                for j in range(
                    int(np.floor((y0 - self.reach) / GRID_CELL)),
                    int(np.floor((y1 + self.reach) / GRID_CELL)) + 1,
                ):
                    grid.setdefault((i, j), []).append(body)
        self._grid = {k: tuple(v) for k, v in grid.items()}
        # the ego body is as tall as the obstacles, so that a vertical overlap is always deeper
        # than any horizontal one and contact normals stay horizontal
        half = [geometry.car_length / 2, geometry.car_width / 2, COLLISION_HEIGHT / 2]
        ego_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        self.ego_half_height = half[2]
        self.ego = p.createMultiBody(1500.0, ego_shape, basePosition=PARKED, physicsClientId=c)
        p.setCollisionFilterPair(self.ego, self.ground, -1, -1, 0, physicsClientId=c)

    # -- construction -------------------------------------------------------------------------

    def _add_boxes(self, boxes: list[tuple[float, float, float, list[float]]]) -> None:
        """One static body holding up to MAX_CHILDREN boxes (cx, cy, yaw, half extents)."""
        for k in range(0, len(boxes), MAX_CHILDREN):
            chunk = [
                (b[0], b[1], b[2], [b[3][0], b[3][1], COLLISION_HEIGHT / 2])
                for b in boxes[k : k + MAX_CHILDREN]
            ]
            shape = p.createCollisionShapeArray(
                [p.GEOM_BOX] * len(chunk),
                halfExtents=[b[3] for b in chunk],
                collisionFramePositions=[[b[0], b[1], b[3][2]] for b in chunk],
                collisionFrameOrientations=[p.getQuaternionFromEuler([0, 0, b[2]]) for b in chunk],
                physicsClientId=self.cid,
            )
            body = p.createMultiBody(0, shape, physicsClientId=self.cid)
            self.obstacles.add(body)
            corners = []
            for cx, cy, yaw, half in chunk:
                c, s = np.cos(yaw), np.sin(yaw)
                for lx, ly in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
                    corners.append(
                        (
                            cx + lx * half[0] * c - ly * half[1] * s,
                            cy + lx * half[0] * s + ly * half[1] * c,
                        )
                    )
            arr = np.array(corners)
            self._aabbs.append((*arr.min(axis=0), *arr.max(axis=0)))
            self._bodies.append(body)

    def _add_barrier(self, b: Barrier) -> None:
        pts = np.asarray(b.points, float)
        nxt = np.roll(pts, -1, axis=0) if b.closed else pts[1:]
        cur = pts if b.closed else pts[:-1]
        boxes = []
        for a, e in zip(cur, nxt, strict=True):
            d = e - a
            seg = float(np.hypot(*d))
            if seg < 1e-6:
                continue
            yaw = float(np.arctan2(d[1], d[0]))
            nx, ny = -d[1] / seg * b.outward, d[0] / seg * b.outward  # away from the road
            mid = (a + e) / 2 + np.array([nx, ny]) * b.thickness / 2
            boxes.append(
                (
                    float(mid[0]),
                    float(mid[1]),
                    yaw,
                    [seg / 2 + SEGMENT_OVERLAP, b.thickness / 2, b.height / 2],
                )
            )
        self._add_boxes(boxes)

    # -- queries ------------------------------------------------------------------------------

    def park_ego(self) -> None:
        """The ego body where a new world has it: high above the ground, clear of every ray."""
        p.resetBasePositionAndOrientation(
            self.ego, PARKED, (0.0, 0.0, 0.0, 1.0), physicsClientId=self.cid
        )

    def place_ego(self, x: float, y: float, yaw: float) -> None:
        p.resetBasePositionAndOrientation(
            self.ego,
            (x, y, self.ego_half_height + EGO_LIFT),
            (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
            physicsClientId=self.cid,
        )

    def near_bodies(self, x: float, y: float) -> tuple[int, ...]:
        """Obstacle bodies whose bounding box is within reach of a car centred at (x, y)."""
        return self._grid.get((int(x // GRID_CELL), int(y // GRID_CELL)), ())

    def contacts(self, x: float, y: float, yaw: float) -> list[Contact]:
        """Contacts (penetrations, and gaps below CONTACT_SLOP) of the ego body at (x, y, yaw)."""
        near = self.near_bodies(x, y)
        if not near:
            return []
        self.place_ego(x, y, yaw)
        out = []
        for body in near:
            for cp in p.getClosestPoints(self.ego, body, CONTACT_SLOP, physicsClientId=self.cid):
                n = cp[7]  # contact normal on B, pointing from B (obstacle) to A (ego)
                norm = math.hypot(n[0], n[1])
                if norm > 1e-9:
                    out.append(Contact((n[0] / norm, n[1] / norm), -float(cp[8]), body))
        return out

    def ray(
        self, a: tuple[float, float], b: tuple[float, float], z: float = 0.5
    ) -> tuple[float, tuple[float, float], tuple[float, float]] | None:
        """First obstacle hit by the segment a -> b at height z: (fraction, point, normal)."""
        hit = p.rayTest([a[0], a[1], z], [b[0], b[1], z], physicsClientId=self.cid)[0]
        if hit[0] < 0 or hit[0] not in self.obstacles:
            return None
        return float(hit[2]), (hit[3][0], hit[3][1]), (hit[4][0], hit[4][1])

    def ray_batch(self, origins: np.ndarray, ends: np.ndarray, z: float = 0.5) -> np.ndarray:
        """Hit fractions (N,) of rays origins -> ends (N, 2) (1.0 where nothing is hit)."""
        frm = np.column_stack((origins, np.full(len(origins), z))).tolist()
        to = np.column_stack((ends, np.full(len(ends), z))).tolist()
        hits = p.rayTestBatch(frm, to, physicsClientId=self.cid)
        return np.array([h[2] if h[0] in self.obstacles else 1.0 for h in hits])

    def save_state(self) -> int:
        return p.saveState(physicsClientId=self.cid)

    def restore_state(self, state_id: int) -> None:
        p.restoreState(stateId=state_id, physicsClientId=self.cid)

    def remove_state(self, state_id: int) -> None:
        p.removeState(stateUniqueId=state_id, physicsClientId=self.cid)

    def close(self) -> None:
        if self.cid >= 0:
            try:
                p.disconnect(physicsClientId=self.cid)
            finally:
                self.cid = -1

    def __del__(self) -> None:  # a participant's sim may be dropped without close()
        try:
            if p.isConnected(self.cid):
                p.disconnect(physicsClientId=self.cid)
        except Exception:  # interpreter shutdown
            pass


# -- worlds kept for later -------------------------------------------------------------------------

_kept: dict[str, World] = {}  # physics key -> a world no one in this process has taken


def physics_key(geometry: WorldGeometry) -> str:
    """What the pybullet world is built from (barriers, boxes, the car's size); markings and the
    road are only drawn, so two geometries that differ there share a world."""
    h = hashlib.sha256()
    for b in geometry.barriers:
        h.update(np.ascontiguousarray(b.points, dtype=np.float64).tobytes())
        h.update(repr((b.closed, b.outward, b.thickness, b.height)).encode())
    for box in geometry.boxes:
        h.update(repr((box.x, box.y, box.yaw, box.length, box.width, box.height)).encode())
    h.update(repr((geometry.car_length, geometry.car_width)).encode())
    return h.hexdigest()


def keep(world: World) -> None:
    """Hold `world` for a later `open_world` of its geometry, in this process or in a child
    forked from it, instead of closing it (its static bodies never move: it is as new once its
    ego body is parked)."""
    key = physics_key(world.geometry)
    if key in _kept:
        world.close()
    else:
        _kept[key] = world


def open_world(geometry: WorldGeometry) -> World:
    """The kept world of this geometry if this process holds one not yet taken (taken once: a
    second simulation of it builds its own), else a new one."""
    world = _kept.pop(physics_key(geometry), None)
    if world is None:
        return World(geometry)
    world.geometry = geometry
    world.park_ego()
    return world


def release_kept() -> None:
    """Close every world this process holds and has not taken (a worker, once it has its own)."""
    while _kept:
        _kept.popitem()[1].close()
