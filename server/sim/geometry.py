"""What a renderer (and the pybullet world builder) needs to know about a task's world.

Everything is in world metres on flat ground (z up); polylines are (N, 2) arrays."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Box:
    """An oriented box standing on the ground: centre (x, y), full size (length, width, height)
    along its own axes, heading `yaw`, and what it is."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    kind: str  # "parked_car" | "curb" | "barrier" | "building"

    def corners(self) -> np.ndarray:
        """(4, 2) footprint corners, counter-clockwise."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return np.column_stack(
            (self.x + loc[:, 0] * c - loc[:, 1] * s, self.y + loc[:, 0] * s + loc[:, 1] * c)
        )


@dataclass(frozen=True)
class Marking:
    """A painted line: polyline, width [m], dashed or solid, colour name."""

    points: np.ndarray
    width: float = 0.15
    dashed: bool = False
    color: str = "white"


@dataclass(frozen=True)
class Barrier:
    """A wall whose inner face follows `points` (a polyline; closed if `closed`). The wall is
    `thickness` thick on the side away from the road (`outward` is +1 when that side is the
    polyline's left, -1 when its right) and `height` tall."""

    points: np.ndarray
    closed: bool
    outward: float
    thickness: float = 1.5
    height: float = 1.0


@dataclass(frozen=True)
class WorldGeometry:
    """A task's static world, for renderers and for building the pybullet world."""

    name: str
    barriers: list[Barrier]
    road_strips: list[tuple[np.ndarray, np.ndarray]]  # (left edge, right edge) polylines
    road_closed: bool  # True: each strip's last point joins its first (a circuit)
    markings: list[Marking]
    boxes: list[Box]  # parked cars, curbs: static obstacles
    start_line: np.ndarray  # (2, 2) segment
    sector_lines: list[np.ndarray] = field(default_factory=list)  # (2, 2) segments
    target: Box | None = None  # the parking spot (kind "spot"), not an obstacle
    car_length: float = 4.5
    car_width: float = 1.8
    car_height: float = 1.3
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # xmin, ymin, xmax, ymax

    def road_polygons(self) -> list[np.ndarray]:
        """Road surface as closed polygons (left edge forward, right edge back); a circuit
        strip gives one polygon per consecutive quad, so that it has no hole to encode."""
        out: list[np.ndarray] = []
        for left, right in self.road_strips:
            if self.road_closed:
                nl, nr = np.roll(left, -1, axis=0), np.roll(right, -1, axis=0)
                out.extend(np.array([left[i], nl[i], nr[i], right[i]]) for i in range(len(left)))
            else:
                out.append(np.vstack((left, right[::-1])))
        return out
