"""High Performance Racing (paper Section 5.1): one lap of a closed circuit, as fast as possible,
within a 3-minute limit.

Laps and sectors: `checkpoints` are lines across the track (barrier to barrier) every
~CHECKPOINT_SPACING metres, the first being the start/finish line. A lap counts only when the car's
centre crosses every checkpoint forward, in order, and then the finish line; so a shortcut across
the infield (which skips checkpoints) never completes a lap. Timing sectors are the checkpoints
grouped into N_SECTORS equal runs. The lap clock starts when the car first crosses the start line
(a standing start EIGHT metres behind it) and crossing times are interpolated within the tick.
Progress is the arc length of the nearest centreline sample; the car is off track when its centre
is beyond a track edge (on the run-off, before the barrier)."""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from server.sim.collision import track_contact
from server.sim.geometry import Barrier, Marking, WorldGeometry
from server.sim.track import Track, project_point, psn_park
from server.sim.vehicle import DEFAULT_PARAMS, STATE_DIM, VX, YAW, VehicleParams, X, Y

RUNOFF = 2.5  # barrier face beyond the track edge [m]
BARRIER_THICKNESS = 1.5  # [m]
CHECKPOINT_SPACING = 100.0  # [m]
N_SECTORS = 3
START_BEHIND = 8.0  # the car starts this far behind the start line [m]
TIME_LIMIT = 180.0  # the paper's 3-minute limit [s]
DATA_DIR = Path(__file__).parent / "data"
EXPERT_FILES = tuple(DATA_DIR / f"racing_expert_{k}.csv" for k in range(5))


@dataclass
class RacingProgress:
    idx: int  # nearest centreline sample (the progress lookup's hint)
    started: bool = False  # crossed the start line
    next_cp: int = 0  # index of the next checkpoint to cross (len(checkpoints): the finish)
    lap_start_t: float = 0.0
    laps: int = 0
    lap_times: tuple[float, ...] = ()
    off_track: bool = False
    off_track_ticks: int = 0
    lap_distance: float = 0.0  # distance driven along the track this lap [m]
    timed_out: bool = False


@dataclass
class RacingTask:
    """A circuit with barriers, checkpoints and expert trajectories (see module doc)."""

    track: Track = field(default_factory=psn_park)
    laps: int = 1
    time_limit: float = TIME_LIMIT
    params: VehicleParams = DEFAULT_PARAMS
    name: str = "racing"

    def __post_init__(self) -> None:
        if self.laps < 1 or self.time_limit <= 0:
            raise ValueError("laps must be >= 1 and time_limit > 0")
        tr = self.track
        n_cp = max(int(round(tr.length / CHECKPOINT_SPACING)), 3 * N_SECTORS)
        self.checkpoint_idx = np.round(np.arange(n_cp) * tr.n / n_cp).astype(int) % tr.n
        reach_l = tr.w_left + RUNOFF + BARRIER_THICKNESS
        reach_r = tr.w_right + RUNOFF + BARRIER_THICKNESS
        c, nl = tr.centerline[self.checkpoint_idx], tr.normal_left[self.checkpoint_idx]
        self.checkpoints = np.stack(
            (
                c + nl * reach_l[self.checkpoint_idx, None],
                c - nl * reach_r[self.checkpoint_idx, None],
            ),
            axis=1,
        )
        tang = np.stack((np.cos(tr.heading), np.sin(tr.heading)), axis=1)
        self._cp_tangent = tang[self.checkpoint_idx]
        self._lim_left = np.ascontiguousarray(tr.w_left + RUNOFF)
        self._lim_right = np.ascontiguousarray(tr.w_right + RUNOFF)
        self._cp_list = [tuple(map(tuple, c.tolist())) for c in self.checkpoints]
        self._cp_tan_list = [tuple(t) for t in self._cp_tangent.tolist()]
        self._wl_list = tr.w_left.tolist()
        self._wr_list = tr.w_right.tolist()
        self._n = tr.n
        self._far = float(max(self._lim_left.max(), self._lim_right.max()) + 5.0)

    @classmethod
    def from_csv(cls, path: str | Path, **kwargs: Any) -> RacingTask:
        return cls(track=Track.from_csv(path), **kwargs)

    # -- world --------------------------------------------------------------------------------

    def geometry(self) -> WorldGeometry:
        tr = self.track
        left, right = tr.edges()
        bl, br = tr.edges(RUNOFF)
        outer_l, outer_r = tr.edges(RUNOFF + 0.3)
        n_cp = len(self.checkpoints)
        sector_cps = [self.checkpoints[(k * n_cp) // N_SECTORS] for k in range(1, N_SECTORS)]
        edge_l = tr.offset_line(tr.w_left - 0.3)
        edge_r = tr.offset_line(-(tr.w_right - 0.3))
        allpts = np.vstack((bl, br))
        lo, hi = allpts.min(axis=0) - 20.0, allpts.max(axis=0) + 20.0
        return WorldGeometry(
            name=tr.name,
            barriers=[
                Barrier(bl, True, +1.0, BARRIER_THICKNESS),
                Barrier(br, True, -1.0, BARRIER_THICKNESS),
            ],
            road_strips=[(left, right)],
            road_closed=True,
            markings=[
                Marking(edge_l, 0.2),
                Marking(edge_r, 0.2),
                Marking(self.checkpoints[0], 0.6, color="white"),
                Marking(np.vstack((outer_l, outer_l[:1])), 0.1, dashed=True, color="grey"),
                Marking(np.vstack((outer_r, outer_r[:1])), 0.1, dashed=True, color="grey"),
            ],
            boxes=[],
            start_line=self.checkpoints[0].copy(),
            sector_lines=[s.copy() for s in sector_cps],
            car_length=self.params.length,
            car_width=self.params.width,
            car_height=self.params.height,
            bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
        )

    # -- episode ------------------------------------------------------------------------------

    def pose_at(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """World pose (x, y, yaw) at arc length s and lateral offset d (positive left)."""
        tr = self.track
        i = int(round(s / tr.ds)) % tr.n
        xy = tr.centerline[i] + tr.normal_left[i] * d
        return float(xy[0]), float(xy[1]), float(tr.heading[i])

    def initial_state(
        self, rng: np.random.Generator, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, RacingProgress]:
        """Standing start START_BEHIND metres before the line; options may set `s` (arc length
        [m]), `d` (lateral offset [m]), `speed` [m/s] or a full `state` (7,)."""
        opts = dict(options or {})
        unknown = set(opts) - {"s", "d", "speed", "state"}
        if unknown:
            raise ValueError(f"unknown racing reset options: {sorted(unknown)}")
        if "state" in opts:
            state = np.asarray(opts["state"], dtype=np.float64).reshape(STATE_DIM).copy()
        else:
            s = float(opts.get("s", self.track.length - START_BEHIND))
            x, y, yaw = self.pose_at(s, float(opts.get("d", 0.0)))
            state = np.zeros(STATE_DIM)
            state[X], state[Y], state[YAW], state[VX] = x, y, yaw, float(opts.get("speed", 0.0))
        idx, _ = self.track.project(state[:2])
        return state, RacingProgress(idx=int(idx))

    def copy_progress(self, progress: RacingProgress) -> RacingProgress:
        return replace(progress)

    def _crossed(self, j: int, ax: float, ay: float, bx: float, by: float) -> float | None:
        """Fraction along a -> b at which the centre crosses checkpoint j forward, or None."""
        (px, py), (qx, qy) = self._cp_list[j]
        tx, ty = self._cp_tan_list[j]
        dx, dy = bx - ax, by - ay
        if dx * tx + dy * ty <= 0.0:
            return None
        ex, ey = qx - px, qy - py
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            return None
        wx, wy = px - ax, py - ay
        t = (wx * ey - wy * ex) / den
        u = (wx * dy - wy * dx) / den
        return t if (0.0 <= t <= 1.0 and 0.0 <= u <= 1.0) else None

    def update(
        self, pr: RacingProgress, s0: np.ndarray, s1: np.ndarray, tick: int, dt: float
    ) -> tuple[dict[str, Any], bool]:
        tr = self.track
        ax, ay, bx, by = float(s0[X]), float(s0[Y]), float(s1[X]), float(s1[Y])
        idx, d = project_point(bx, by, tr.centerline, tr.normal_left, pr.idx, 40)
        if abs(d) > self._far:  # lost the local window (e.g. across the infield): search all
            idx, d = project_point(bx, by, tr.centerline, tr.normal_left, 0, -1)
        n = self._n
        step = (idx - pr.idx + n // 2) % n - n // 2
        pr.lap_distance += step * tr.ds
        pr.idx = idx
        pr.off_track = bool(d > self._wl_list[idx] or -d > self._wr_list[idx])
        pr.off_track_ticks += int(pr.off_track)
        n_cp = len(self._cp_list)
        if tick > 0:
            if not pr.started:
                f = self._crossed(0, ax, ay, bx, by)
                if f is not None:
                    pr.started, pr.next_cp = True, 1
                    pr.lap_start_t = (tick - 1 + f) * dt
                    pr.lap_distance = 0.0
            elif pr.next_cp < n_cp:
                if self._crossed(pr.next_cp, ax, ay, bx, by) is not None:
                    pr.next_cp += 1
            else:
                f = self._crossed(0, ax, ay, bx, by)
                if f is not None:
                    t_cross = (tick - 1 + f) * dt
                    pr.lap_times = pr.lap_times + (t_cross - pr.lap_start_t,)
                    pr.laps += 1
                    pr.lap_start_t, pr.next_cp, pr.lap_distance = t_cross, 1, 0.0
        t = tick * dt
        pr.timed_out = t >= self.time_limit
        done = pr.laps >= self.laps or pr.timed_out
        passed = max(pr.next_cp - 1, 0) if pr.started else 0
        outcome = {
            "progress": idx * tr.ds,  # arc length of the nearest centreline point [m]
            "lateral": d,  # signed offset from the centreline, positive left [m]
            "lap_progress": passed / n_cp,  # share of checkpoints passed this lap
            "sector": min(passed * N_SECTORS // n_cp, N_SECTORS - 1),
            "checkpoint": pr.next_cp,
            "started": pr.started,
            "laps": pr.laps,
            "lap_time": pr.lap_times[-1] if pr.lap_times else None,
            "lap_times": list(pr.lap_times),
            "current_lap_time": (t - pr.lap_start_t) if pr.started else 0.0,
            "off_track": pr.off_track,
            "off_track_ticks": pr.off_track_ticks,
            "timed_out": pr.timed_out,
        }
        return outcome, done

    # -- planners -----------------------------------------------------------------------------

    def rollout_checker(
        self, state: np.ndarray, progress: RacingProgress, batch: int
    ) -> Callable[[np.ndarray, np.ndarray], None]:
        """A collision test for rollouts: the car's rectangle against the barrier faces."""
        tr, hl, hw = self.track, self.params.length / 2, self.params.width / 2
        hint = np.full(batch, progress.idx, dtype=np.int64)

        def check(S: np.ndarray, out: np.ndarray) -> None:
            track_contact(
                S,
                hint,
                tr.centerline,
                tr.normal_left,
                tr.heading,
                self._lim_left,
                self._lim_right,
                hl,
                hw,
                40,
                out,
            )

        return check

    @cached_property
    def expert_trajectories(self) -> list[np.ndarray]:
        """B = 5 expert laps, arrays (N, 8): t, x, y, speed, yaw, steer, throttle, brake
        (generated by `python scripts/gen_racing_experts.py` for the default circuit)."""
        if self.track.name != "psn_park":
            raise ValueError(
                "expert trajectories are stored for the psn_park circuit only; "
                "generate others with scripts/gen_racing_experts.py"
            )
        missing = [str(f) for f in EXPERT_FILES if not f.exists()]
        if missing:
            raise FileNotFoundError(f"missing {missing}: run python scripts/gen_racing_experts.py")
        return [load_expert(f) for f in EXPERT_FILES]


EXPERT_COLUMNS = ("t", "x", "y", "speed", "yaw", "steer", "throttle", "brake")


def load_expert(path: Path) -> np.ndarray:
    with open(path) as fh:
        rows = [r for r in csv.reader(line for line in fh if not line.startswith("#"))]
    header, body = rows[0], rows[1:]
    if tuple(header) != EXPERT_COLUMNS:
        raise ValueError(f"{path}: expected columns {EXPERT_COLUMNS}, got {header}")
    return np.array(body, dtype=float)
