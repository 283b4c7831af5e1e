"""Parallel Parking (paper Section 5.2): a four-lane street with parking lanes and curbs; two
stationary cars leave a 13 m gap at the right-hand curb. The car approaches along the right lane
(approach phase), stops beside the gap, and parks (parking phase).

Layout (x along the street, the ego car drives towards +x, y to its left; metres):
    y < 0            sidewalk behind a 15 cm curb (an obstacle)
    0 .. 2.4         parking lane; parked cars at y = 1.2; the gap is x in [-6.5, 6.5]
    2.4 .. 9.4       two lanes towards +x (lane centres 4.15 and 7.65)
    9.4 .. 16.4      two lanes towards -x, double yellow line at 9.4
    16.4 .. 18.8     far parking lane with parked cars; far sidewalk beyond y = 18.8
The parking phase begins the first tick the car is in the parking zone beside or in the gap
(x in [-8, 16], y < 6.5) and almost stopped (|v| < 0.5 m/s), or once it enters the gap's parking
lane. Success ("parked"): centre within `Spot.tol_x`, `Spot.tol_y` of the spot's centre, heading
within `Spot.tol_yaw`, and |v| < `Spot.v_stop`. Parking time runs from the parking phase's start.
Start poses: in-distribution headings are within +-5 degrees of the lane; out-of-distribution
headings are 15-30 degrees off it, to either side."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from server.sim.collision import boxes_contact
from server.sim.geometry import Box, Marking, WorldGeometry
from server.sim.vehicle import DEFAULT_PARAMS, STATE_DIM, VX, VY, YAW, VehicleParams, X, Y

GAP = 13.0  # the paper's gap between the two stationary cars [m]
PARKING_LANE = 2.4
LANE = 3.5
STREET_WIDTH = 2 * PARKING_LANE + 4 * LANE  # 18.8 m curb to curb
STREET_X = (-90.0, 45.0)
CURB_HEIGHT = 0.15
SIDEWALK = 3.0
APPROACH_X = -45.0
LANE1_Y = PARKING_LANE + LANE / 2  # 4.15
TIME_LIMIT = 90.0  # [s] offline default; a study uses its trial.time_limit_s (task_kwargs)
# The discretised approach region (Section 5.2: "we discretize the high-level state space near
# the parking spot"): start-of-parking states, stopped and parallel to the curb, on a grid of
# cells beside and just behind the front parked car. Cells are 1.5 m along the street (a third
# of a car length: the scale at which the reversing start changes the manoeuvre) by 0.4 m across
# (about the spot's lateral tolerance, 0.45 m). PSN samples B = 8 of these per attempt; the
# parking phi_zpd table has one cell per candidate.
CANDIDATE_X = (4.0, 5.5, 7.0, 8.5, 10.0, 11.5)  # cell centres along the street [m]
CANDIDATE_Y = (3.5, 3.9, 4.3)  # cell centres from the curb [m]
CELL_X, CELL_Y = 1.5, 0.4  # cell sizes [m]
N_CANDIDATES = len(CANDIDATE_Y) * len(CANDIDATE_X)
ZONE = (-8.0, 16.0, 6.5)  # parking zone: x_min, x_max, y_max


@dataclass(frozen=True)
class Spot:
    """The target pose between the two parked cars and the success tolerances."""

    x: float = 0.0
    y: float = PARKING_LANE / 2
    yaw: float = 0.0
    tol_x: float = 1.5  # [m]
    tol_y: float = 0.45  # [m]
    tol_yaw: float = 0.12  # [rad] (about 7 degrees)
    v_stop: float = 0.1  # [m/s]


@dataclass
class ParkingProgress:
    phase: str = "approach"  # "approach" | "parking"
    parking_start_t: float | None = None
    parked: bool = False
    parked_t: float | None = None
    left_street: bool = False
    timed_out: bool = False


@dataclass
class ParkingTask:
    """The street, the spot, start poses and the candidate parking-phase starts (the cells of
    the approach region, of which PSN samples B = 8)."""

    params: VehicleParams = DEFAULT_PARAMS
    time_limit: float = TIME_LIMIT
    start: str = "in_distribution"  # default reset kind
    spot: Spot = field(default_factory=Spot)
    name: str = "parking"

    def __post_init__(self) -> None:
        if self.start not in ("in_distribution", "out_of_distribution", "candidate"):
            raise ValueError(f"unknown parking start {self.start!r}")
        self._boxes = self._make_boxes()
        self._box_array = np.array(
            [[b.x, b.y, b.yaw, b.length / 2, b.width / 2] for b in self._boxes]
        )

    # -- world --------------------------------------------------------------------------------

    def _make_boxes(self) -> list[Box]:
        p = self.params
        half = GAP / 2 + p.length / 2
        y_park, y_far = PARKING_LANE / 2, STREET_WIDTH - PARKING_LANE / 2
        cars = [
            Box(-half, y_park, 0.0, p.length, p.width, 1.4, "parked_car"),
            Box(half, y_park, 0.0, p.length, p.width, 1.4, "parked_car"),
        ]
        # the rest of the street's parked cars (with irregular gaps, none big enough to park)
        for x in (-16.5, -24.0, -38.0, 17.2, 24.6, 33.0):
            cars.append(Box(x, y_park, 0.0, p.length, p.width, 1.4, "parked_car"))
        for x in (-60.0, -46.0, -38.5, -20.0, -12.5, 3.0, 10.3, 27.0):
            cars.append(Box(x, y_far, np.pi, p.length, p.width, 1.4, "parked_car"))
        length = STREET_X[1] - STREET_X[0]
        cx = (STREET_X[0] + STREET_X[1]) / 2
        curbs = [
            Box(cx, -SIDEWALK / 2, 0.0, length, SIDEWALK, CURB_HEIGHT, "curb"),
            Box(cx, STREET_WIDTH + SIDEWALK / 2, 0.0, length, SIDEWALK, CURB_HEIGHT, "curb"),
        ]
        return cars + curbs

    def geometry(self) -> WorldGeometry:
        x0, x1 = STREET_X
        xs = np.array([x0, x1])

        def line(y: float) -> np.ndarray:
            return np.column_stack((xs, [y, y]))

        s = self.spot
        markings = [
            Marking(line(PARKING_LANE), 0.12),
            Marking(line(STREET_WIDTH - PARKING_LANE), 0.12),
            Marking(line(PARKING_LANE + LANE), 0.12, dashed=True),
            Marking(line(STREET_WIDTH - PARKING_LANE - LANE), 0.12, dashed=True),
            Marking(line(STREET_WIDTH / 2 - 0.1), 0.1, color="yellow"),
            Marking(line(STREET_WIDTH / 2 + 0.1), 0.1, color="yellow"),
        ]
        left = np.column_stack((xs, [STREET_WIDTH, STREET_WIDTH]))
        right = np.column_stack((xs, [0.0, 0.0]))
        return WorldGeometry(
            name="street",
            barriers=[],
            road_strips=[(left, right)],
            road_closed=False,
            markings=markings,
            boxes=list(self._boxes),
            start_line=np.array([[APPROACH_X, PARKING_LANE], [APPROACH_X, PARKING_LANE + LANE]]),
            target=Box(s.x, s.y, s.yaw, GAP, PARKING_LANE, 0.0, "spot"),
            car_length=self.params.length,
            car_width=self.params.width,
            car_height=self.params.height,
            bounds=(x0, -SIDEWALK, x1, STREET_WIDTH + SIDEWALK),
        )

    # -- start states -------------------------------------------------------------------------

    def start_states(self, kind: str, n: int = 8, seed: int = 0) -> np.ndarray:
        """n approach-phase start states (n, 7) of `kind` "in_distribution" (heading within
        +-5 deg of the lane) or "out_of_distribution" (15-30 deg off, either side)."""
        rng = np.random.default_rng(seed)
        return np.array([self._start(kind, rng) for _ in range(n)])

    def _start(self, kind: str, rng: np.random.Generator) -> np.ndarray:
        if kind == "in_distribution":
            yaw = rng.uniform(-np.deg2rad(5), np.deg2rad(5))
        elif kind == "out_of_distribution":
            yaw = rng.choice([-1.0, 1.0]) * rng.uniform(np.deg2rad(15), np.deg2rad(30))
        else:
            raise ValueError(f"unknown start kind {kind!r}: in_distribution | out_of_distribution")
        s = np.zeros(STATE_DIM)
        s[X], s[Y], s[YAW] = APPROACH_X, LANE1_Y, yaw
        return s

    @property
    def parking_start_candidates(self) -> np.ndarray:
        """The candidate start-of-parking states (N_CANDIDATES, 7), one per cell centre of the
        approach region, row by row (y), x increasing: stopped, parallel to the curb."""
        out = []
        for y in CANDIDATE_Y:
            for x in CANDIDATE_X:
                s = np.zeros(STATE_DIM)
                s[X], s[Y] = x, y
                out.append(s)
        return np.array(out)

    def initial_state(
        self, rng: np.random.Generator, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, ParkingProgress]:
        """options: `start` ("in_distribution" | "out_of_distribution" | "candidate"),
        `index` (candidate 0..N_CANDIDATES-1), or a full `state` (7,)."""
        opts = dict(options or {})
        unknown = set(opts) - {"start", "index", "state"}
        if unknown:
            raise ValueError(f"unknown parking reset options: {sorted(unknown)}")
        if "state" in opts:
            state = np.asarray(opts["state"], dtype=np.float64).reshape(STATE_DIM).copy()
        else:
            kind = opts.get("start", self.start)
            if kind == "candidate":
                k = int(opts.get("index", 0))
                if not 0 <= k < N_CANDIDATES:
                    raise ValueError(f"candidate index must be in 0..{N_CANDIDATES - 1}")
                state = self.parking_start_candidates[k].copy()
            else:
                state = self._start(kind, rng)
        return state, ParkingProgress()

    def copy_progress(self, progress: ParkingProgress) -> ParkingProgress:
        return replace(progress)

    # -- progress -----------------------------------------------------------------------------

    def in_spot(self, state: np.ndarray) -> bool:
        """Within the position and heading tolerances and stopped."""
        s = self.spot
        dyaw = (state[YAW] - s.yaw + np.pi) % (2 * np.pi) - np.pi
        return bool(
            abs(state[X] - s.x) <= s.tol_x
            and abs(state[Y] - s.y) <= s.tol_y
            and abs(dyaw) <= s.tol_yaw
            and np.hypot(state[VX], state[VY]) < s.v_stop
        )

    def update(
        self, pr: ParkingProgress, s0: np.ndarray, s1: np.ndarray, tick: int, dt: float
    ) -> tuple[dict[str, Any], bool]:
        t = tick * dt
        x, y = float(s1[X]), float(s1[Y])
        v = float(np.hypot(s1[VX], s1[VY]))
        if pr.phase == "approach":
            in_zone = ZONE[0] <= x <= ZONE[1] and y <= ZONE[2]
            in_gap = -GAP / 2 <= x <= GAP / 2 and y < PARKING_LANE
            if (in_zone and v < 0.5) or in_gap:
                pr.phase, pr.parking_start_t = "parking", t
        if pr.phase == "parking" and not pr.parked and self.in_spot(s1):
            pr.parked, pr.parked_t = True, t
        pr.left_street = not (STREET_X[0] <= x <= STREET_X[1])
        pr.timed_out = t >= self.time_limit
        done = pr.parked or pr.left_street or pr.timed_out
        s = self.spot
        parking_time = None
        if pr.parked:
            # parked_t is set only in the parking phase, after parking_start_t
            assert pr.parked_t is not None and pr.parking_start_t is not None
            parking_time = pr.parked_t - pr.parking_start_t
        outcome = {
            "phase": pr.phase,
            "parking_start_t": pr.parking_start_t,
            "parked": pr.parked,
            "parking_time": parking_time,
            "distance_to_spot": float(np.hypot(x - s.x, y - s.y)),
            "heading_error": float((s1[YAW] - s.yaw + np.pi) % (2 * np.pi) - np.pi),
            "left_street": pr.left_street,
            "timed_out": pr.timed_out,
        }
        return outcome, done

    # -- planners -----------------------------------------------------------------------------

    def rollout_checker(
        self, state: np.ndarray, progress: ParkingProgress, batch: int
    ) -> Callable[[np.ndarray, np.ndarray], None]:
        """A collision test for rollouts: the car's rectangle against every box (SAT)."""
        hl, hw, boxes = self.params.length / 2, self.params.width / 2, self._box_array

        def check(S: np.ndarray, out: np.ndarray) -> None:
            boxes_contact(S, boxes, hl, hw, out)

        return check
