"""`psnlab bench nudge`: does PSN nudge towards learnable states, and do its shipped estimators
let it choose?

Planted-phi check of the mechanism (Section 3, Eq. 2, Algorithm 1): PSN is given a phi_zpd that
is 1 inside one region of the state space and 0 elsewhere. The same seeded scripted novice
drives under `psn` and under `blended` (alpha = 0.8, the protocols' value), and we measure the
share of its time (racing) or of its attempts (parking) spent in the region. The regions are
drawn from a seeded generator by a rule that never looks at PSN's candidates (below), so the
benchmark asks whether PSN nudges towards learnable states in general, not whether it can pick
a candidate that *is* the region. Per region it reports how many candidates pass through it:
where none does PSN cannot get there by choosing, where all do choosing changes nothing; the
claim under test is the case in between, where PSN must spend more of the novice's time in the
region than blended does.

Racing (`racing_regions`): `N_RACING_REGIONS` patches of the track surface. Each draws, in this
order, from `np.random.default_rng(REGION_SEED)`: its start along the track s0 ~ U[0, L) (L the
lap's length, 3,202 m), its length ~ U[60, 120] m, its lateral width ~ U[2, 4] m and its
centre's lateral offset ~ U[-h, h], h = the track's smallest half-width over the patch - 1 m
(the car's half-width) - width / 2, so that the band lies on the drivable surface. A state is
inside when its projection on the centreline is in [s0, s0 + length) and its signed lateral
offset is in the band. `candidates_through`: how many of PSN's B = 5 expert laps (the lines its
routes follow, `prepared_lines(task, corridor_m)[:B]`, points 1 m apart) have at least one
point inside the region; `n_candidates` = B. Blended's expert follows the fastest of them
(lap 0), and `blended_lap_through` says whether that lap is one of them. Each run starts 150 m
before the region at 20 m/s on the centreline and lasts 12 s; `RACING_RUNS` seeds per region.
The novice (`CentrelineNovice`) follows the centreline at 80 % of the expert laps' slowest
speed there, with a seeded steering wobble and a reaction lag.

Parking (`parking_regions`): `N_PARKING_REGIONS` rectangles of the start-of-parking state space
(the approach region: x in [3.25, 12.25] m, y in [3.3, 4.5] m from the curb, the union of the
18 cells of `server/sim/parking.py`). Each draws, in this order, from
`np.random.default_rng(REGION_SEED + 1)`: its length along the street ~ U[1.5, 4.5] m (one to
three cells), its width across ~ U[0.4, 0.8] m (one to two cells), then its lower-left corner
uniformly where the rectangle fits in the approach region. An attempt counts when its approach
ends (the parking phase starts: the car has stopped beside the gap) inside the rectangle.
`candidates_through`: how many of the 18 candidate start-of-parking states (the cell centres,
`ParkingTask.parking_start_candidates`, which is what PSN scores: phi of the candidate) lie in
the rectangle; `n_candidates` = 18. Each attempt's beam samples B = 8 of the 18, so a region
with k candidates is in an attempt's beam with probability 1 - C(18 - k, 8) / C(18, 8).
`PARKING_ATTEMPTS` seeds per region; the novice drives down the lane at 4 m/s and brakes where
it believes it should, at a seeded x along the gap. Blended's control does not read phi, so
its attempts are driven once and scored against every region.

Per region: `share_psn`, `share_blended` (mean over runs), and `diff_ci95_low/high`, the 95 %
percentile bootstrap interval of the mean paired difference (PSN run minus blended run of the
same seed: same novice, same wobble). Two diagnostics say why a region comes out as it does:
`share_psn_fixed_alpha`, PSN with `adaptive_alpha=False` (the beam and its choice, without
Algorithm 1's alpha' = alpha (1 - phi), which is 0 where the planted phi is 1: inside the region
PSN hands the car to the novice), and `psn_chose_region`: racing, the share of PSN's beam
searches whose candidates' mean phi differed in which PSN chose the one of highest mean phi;
parking, the share of PSN's attempts whose goal (the chosen candidate) lies in the region.

With the shipped defaults (server/assist/data) it reports what the beam looks like in practice:
the median spread (max - min over the beam) of each term of J per decision, and how many
distinct candidates were chosen (racing: 40 s of the novice under PSN from the start line;
parking: 16 attempts, each sampling its own B = 8 cells).

Runs are independent and seeded, so they are spread over `workers` processes (2) and the
figures do not depend on how many."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from server.bench.report import emit

ALPHA = 0.8  # the protocols' assistance level (racing.yaml, parking.yaml)
REGION_SEED = 7
N_RACING_REGIONS = 12
N_PARKING_REGIONS = 5
RACING_RUNS = 8  # seeds per racing region and mode
RACING_SECONDS = 12.0
RACING_LEAD_M = 150.0  # a run starts this far before its region
PARKING_ATTEMPTS = 20  # seeds per parking region and mode
CAR_HALF_WIDTH_M = 1.0  # a racing band keeps this far inside the track's edges
PARKING_BOX = ((3.25, 12.25), (3.3, 4.5))  # the approach region's extent (x, y) [m]
TUBE_M = 1.5  # half-width of `racing_region`'s tube around one lap
SHIPPED_RACING_S = 40.0  # the shipped default's run from the start line
SHIPPED_PARKING_ATTEMPTS = 16


class PlantedZPD:
    """phi = 1 where `inside(states)` is True, 0 elsewhere (an estimator's call interface)."""

    def __init__(self, inside: Any) -> None:
        self.inside = inside

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.inside(np.atleast_2d(np.asarray(states, float))).astype(float)


def _paired_bootstrap(
    a: np.ndarray, b: np.ndarray, n: int = 4000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(a - b) over paired runs and its 95 % percentile bootstrap interval (runs
    resampled with replacement)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    idx = np.random.default_rng(seed).integers(0, len(d), (n, len(d)))
    boot = d[idx].mean(1)
    return float(d.mean()), float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def _spread(values: list[tuple[float, ...]]) -> float:
    return float(np.median([max(v) - min(v) for v in values])) if values else float("nan")


def _map(fn: Callable[[Any], Any], jobs: list[Any], workers: int) -> list[Any]:
    """`fn` over `jobs`, in order; in `workers` fresh processes when more than one."""
    if workers <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    ctx = multiprocessing.get_context("spawn")  # no pybullet or numba state inherited
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx) as ex:
        return list(ex.map(fn, jobs, chunksize=1))


# -- racing ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackPatch:
    """A patch of the track surface: arc length [s0, s0 + length) along the centreline (modulo
    the lap) and signed lateral offset (positive left) in [d_lo, d_hi]."""

    s0: float
    length: float
    d_lo: float
    d_hi: float

    @property
    def label(self) -> str:
        return f"s {self.s0:.0f}+{self.length:.0f} m, d {self.d_lo:+.2f}..{self.d_hi:+.2f} m"

    def inside_xy(self, track: Any, xy: np.ndarray) -> np.ndarray:
        idx, d = track.project(np.asarray(xy, float).reshape(-1, 2))
        along = (track.progress(idx) - self.s0) % track.length < self.length
        return along & (d >= self.d_lo) & (d <= self.d_hi)

    def planted(self, track: Any) -> PlantedZPD:
        return PlantedZPD(lambda states: self.inside_xy(track, states[:, :2]))


def racing_regions(
    track: Any, n: int = N_RACING_REGIONS, seed: int = REGION_SEED
) -> list[TrackPatch]:
    """The module docstring's rule: drawn from the seed and the track alone."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s0 = float(rng.uniform(0.0, track.length))
        length = float(rng.uniform(60.0, 120.0))
        width = float(rng.uniform(2.0, 4.0))
        i = np.floor(s0 / track.ds).astype(int) + np.arange(int(np.ceil(length / track.ds)) + 1)
        i %= track.n
        h_left = float(track.w_left[i].min()) - CAR_HALF_WIDTH_M - width / 2
        h_right = float(track.w_right[i].min()) - CAR_HALF_WIDTH_M - width / 2
        centre = float(rng.uniform(-h_right, h_left))
        out.append(TrackPatch(s0, length, centre - width / 2, centre + width / 2))
    return out


def laps_through(
    task: Any, region: TrackPatch, beam: int = 5, corridor_m: float = 1.5
) -> list[int]:
    """Which of PSN's B expert laps (as its routes follow them) have a point inside `region`."""
    from server.control.racing_expert import prepared_lines

    lines = prepared_lines(task, corridor_m)[:beam]
    return [k for k, ln in enumerate(lines) if bool(region.inside_xy(task.track, ln[:, :2]).any())]


def blended_lap(task: Any) -> int:
    """The lap blended's expert follows: RacingExpert's default, the fastest recorded one."""
    return int(np.argmin([float(np.asarray(e)[-1, 0]) for e in task.expert_trajectories]))


class CentrelineNovice:
    """A seeded scripted novice: the centreline at a cautious pace, a wobble and a lag."""

    def __init__(self, task: Any, seed: int, dt: float) -> None:
        from server.control.racing_expert import prepared_lines
        from server.sim.driver import PathFollower

        tr = task.track
        lines = prepared_lines(task, 1.5)
        speed = np.full(tr.n, np.inf)
        for ln in lines:
            idx, _ = tr.project(ln[:, :2])
            np.minimum.at(speed, idx, ln[:, 2])
        speed = np.where(np.isfinite(speed), speed, np.nanmedian(speed[np.isfinite(speed)]))
        self.follow = PathFollower(tr.centerline, 0.8 * speed, task.params)
        self.rng, self.dt = np.random.default_rng(seed), dt
        self.ou, self.u = 0.0, np.zeros(3)

    def __call__(self, state: np.ndarray) -> np.ndarray:
        u = self.follow(state[None, :])[0]
        self.ou += -1.5 * self.ou * self.dt + 0.15 * np.sqrt(3.0 * self.dt) * self.rng.normal()
        u[0] += self.ou
        self.u += min(self.dt / 0.2, 1.0) * (u - self.u)
        return np.clip(self.u, [-1, 0, 0], [1, 1, 1])


def racing_region(task: Any) -> tuple[Any, float, int]:
    """(inside(states), where the region starts along the track [m], the planted lap): a tube
    around another lap than blended's over the 80 m where it is farthest from blended's lap.
    Not one of the benchmark's regions (it *is* a candidate); the unit tests of PSN's choice
    use it."""
    from server.control.racing_expert import prepared_lines

    tr = task.track
    lines = prepared_lines(task, 1.5)
    blended_line = blended_lap(task)
    offsets = []
    for ln in lines:
        idx, d = tr.project(ln[:, :2])
        tot, cnt = np.zeros(tr.n), np.zeros(tr.n)
        np.add.at(tot, idx, d)
        np.add.at(cnt, idx, 1)
        offsets.append(
            np.interp(
                np.arange(tr.n), np.flatnonzero(cnt), tot[cnt > 0] / cnt[cnt > 0], period=tr.n
            )
        )
    window = int(80.0 / tr.ds)
    best = (-1.0, 0, 0)
    for k in range(len(lines)):
        if k == blended_line:
            continue
        gap = np.abs(offsets[k] - offsets[blended_line])
        smooth = np.convolve(np.r_[gap, gap[:window]], np.ones(window) / window, "valid")[: tr.n]
        i = int(np.argmax(smooth))
        if smooth[i] > best[0]:
            best = (float(smooth[i]), i, k)
    _, i0, k = best
    line = lines[k]
    s0 = float(tr.progress(i0))
    span = window * tr.ds

    def inside(states: np.ndarray) -> np.ndarray:
        idx, _ = tr.project(states[:, :2])
        along = (tr.progress(idx) - s0) % tr.length < span
        d2 = ((states[:, None, :2] - line[None, :, :2]) ** 2).sum(-1).min(1)
        return along & (d2 < TUBE_M**2)

    return inside, s0, k


@dataclass(frozen=True)
class RacingRun:
    mode: str  # "psn" | "blended"
    seed: int
    s_start: float | None  # None: the start line, standing
    seconds: float
    region: TrackPatch | None = None  # planted phi; None: the shipped default
    adaptive_alpha: bool = True


def racing_run(job: RacingRun) -> dict[str, Any]:
    """One run: the share of its ticks inside the planted region, and PSN's beam records."""
    from server.assist.policy import make_policy
    from server.assist.zpd import load_default
    from server.sim.racing import RacingTask
    from server.sim.simulation import Simulation

    task = RacingTask()
    sim = Simulation(task, seed=job.seed)
    params: dict[str, Any] = {"alpha": ALPHA, "seed": job.seed}
    if not job.adaptive_alpha:
        params["adaptive_alpha"] = False
    pol = make_policy(job.mode, task, params)
    phi: Any = load_default("racing") if job.region is None else job.region.planted(task.track)
    pol.phi_zpd = phi  # a planted phi has an estimator's call interface
    opts = None if job.s_start is None else {"s": job.s_start, "speed": 20.0}
    info = sim.reset(seed=job.seed, options=opts)
    pol.reset(sim)
    novice = CentrelineNovice(task, job.seed, sim.dt)
    inside, records = 0, []
    n = int(job.seconds / sim.dt)
    for _ in range(n):
        d = pol.act(sim, novice(np.asarray(info.state)))
        if d.beam is not None:
            records.append(d.beam)
        info = sim.step(d.applied)
        if job.region is not None:
            inside += int(job.region.inside_xy(task.track, np.asarray(info.state)[:2])[0])
        if info.done:
            break
    pol.close()
    sim.close()
    return {"share": inside / n, "records": records}


def _chose_most_phi(records: Iterable[Any]) -> float:
    """Of the beam searches whose candidates' mean phi differed, the share where PSN chose a
    candidate of the highest mean phi (nan: none differed)."""
    hits = [
        r.phi_mean[r.chosen] >= max(r.phi_mean) - 1e-12
        for r in records
        if max(r.phi_mean) - min(r.phi_mean) > 1e-12
    ]
    return float(np.mean(hits)) if hits else float("nan")


def racing(
    n_regions: int = N_RACING_REGIONS,
    runs: int = RACING_RUNS,
    workers: int = 2,
    shipped_seconds: float = SHIPPED_RACING_S,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-region entries, and the shipped default's beam spreads."""
    from server.sim.racing import RacingTask

    task = RacingTask()
    beam = 5
    regions = racing_regions(task.track, n_regions)
    through = [laps_through(task, r, beam) for r in regions]
    jobs: list[RacingRun] = []
    for reg, thr in zip(regions, through, strict=True):
        start = (reg.s0 - RACING_LEAD_M) % task.track.length
        for seed in range(runs):
            jobs.append(RacingRun("psn", seed, start, RACING_SECONDS, reg))
            jobs.append(RacingRun("blended", seed, start, RACING_SECONDS, reg))
            if 0 < len(thr) < beam:
                jobs.append(RacingRun("psn", seed, start, RACING_SECONDS, reg, False))
    jobs.append(RacingRun("psn", 0, None, shipped_seconds))  # the shipped default
    out = dict(zip(jobs, _map(racing_run, jobs, workers), strict=True))
    entries = []
    lap_b = blended_lap(task)
    for reg, thr in zip(regions, through, strict=True):

        def of(mode: str, adaptive: bool = True, reg: TrackPatch = reg) -> list[dict[str, Any]]:
            return [
                v
                for k, v in out.items()
                if k.region == reg and k.mode == mode and k.adaptive_alpha == adaptive
            ]

        psn, bl, fixed = of("psn"), of("blended"), of("psn", False)
        a = np.array([v["share"] for v in psn])
        b = np.array([v["share"] for v in bl])
        diff, lo, hi = _paired_bootstrap(a, b)
        entries.append(
            {
                "task": "racing",
                "region": reg.label,
                "n_candidates": beam,
                "candidates_through": len(thr),
                "share_psn": float(a.mean()),
                "share_blended": float(b.mean()),
                "diff": diff,
                "diff_ci95_low": lo,
                "diff_ci95_high": hi,
                "share_psn_fixed_alpha": (
                    float(np.mean([v["share"] for v in fixed])) if fixed else None
                ),
                "psn_chose_region": _chose_most_phi(r for v in psn for r in v["records"]),
                "through_ids": thr,
                "blended_lap_through": lap_b in thr,
                "runs": len(a),
                "bounds": asdict(reg),
            }
        )
    records = out[jobs[-1]]["records"]
    shipped = {
        "racing_decisions": len(records),
        "racing_phi_spread_median": _spread([r.phi_mean for r in records]),
        "racing_r_spread_median": _spread([r.reward for r in records]),
        "racing_distinct_candidates": len({r.chosen_id for r in records}),
    }
    return entries, shipped


# -- parking -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreetBox:
    """A rectangle of the start-of-parking state space: x in [x_lo, x_hi], y in [y_lo, y_hi]
    (metres; x along the street, y from the curb)."""

    x_lo: float
    x_hi: float
    y_lo: float
    y_hi: float

    @property
    def label(self) -> str:
        return f"x {self.x_lo:.2f}..{self.x_hi:.2f} m, y {self.y_lo:.2f}..{self.y_hi:.2f} m"

    def inside_xy(self, xy: np.ndarray) -> np.ndarray:
        p = np.asarray(xy, float).reshape(-1, 2)
        return (
            (p[:, 0] >= self.x_lo)
            & (p[:, 0] <= self.x_hi)
            & (p[:, 1] >= self.y_lo)
            & (p[:, 1] <= self.y_hi)
        )

    def planted(self) -> PlantedZPD:
        return PlantedZPD(lambda states: self.inside_xy(states[:, :2]))


def parking_regions(n: int = N_PARKING_REGIONS, seed: int = REGION_SEED + 1) -> list[StreetBox]:
    """The module docstring's rule: drawn from the seed and the approach region's extent."""
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1) = PARKING_BOX
    out = []
    for _ in range(n):
        length = float(rng.uniform(1.5, 4.5))
        width = float(rng.uniform(0.4, 0.8))
        xl = float(rng.uniform(x0, x1 - length))
        yl = float(rng.uniform(y0, y1 - width))
        out.append(StreetBox(xl, xl + length, yl, yl + width))
    return out


def cells_in(region: StreetBox) -> list[int]:
    """The candidate start-of-parking states (cell centres) inside `region`, by index."""
    from server.sim.parking import ParkingTask

    c = ParkingTask().parking_start_candidates[:, :2]
    return [int(i) for i in np.flatnonzero(region.inside_xy(c))]


def _parking_novice(seed: int) -> Any:
    from server.sim.parking import LANE1_Y

    x_stop = np.random.default_rng(seed + 101).uniform(3.0, 14.0)

    def control(state: np.ndarray) -> np.ndarray:
        steer = np.clip(-0.4 * (state[1] - LANE1_Y) - 1.2 * state[2], -1.0, 1.0)
        v_target = 4.0 if state[0] < x_stop else 0.0
        a = 0.5 * (v_target - state[3])
        return np.array([steer, np.clip(a, 0, 1), np.clip(-a, 0, 1)])

    return control


@dataclass(frozen=True)
class ParkingRun:
    mode: str
    seed: int
    region: StreetBox | None = None  # planted phi; None: none (blended) or, for psn, the default
    adaptive_alpha: bool = True
    first_tick_only: bool = False  # the shipped default: the beam drawn at reset, nothing driven


def parking_attempt(job: ParkingRun) -> dict[str, Any]:
    """The approach's end (x, y) of one attempt, PSN's goal candidate and its beam record."""
    from server.assist.policy import make_policy
    from server.assist.zpd import load_default
    from server.sim.parking import ParkingTask
    from server.sim.simulation import Simulation

    task = ParkingTask()
    sim = Simulation(task, seed=job.seed)
    params: dict[str, Any] = {"alpha": ALPHA, "nmpc_sync": True, "seed": 0}
    if not job.adaptive_alpha:
        params["adaptive_alpha"] = False
    pol = make_policy(job.mode, task, params)
    if job.region is not None:
        planted: Any = job.region.planted()  # an estimator's call interface
        pol.phi_zpd = planted
    elif job.mode == "psn":
        pol.phi_zpd = load_default("parking")
    info = sim.reset(seed=job.seed, options={"start": "in_distribution"})
    pol.reset(sim)
    novice = _parking_novice(job.seed)
    record = None
    candidate = getattr(pol, "candidate", None)
    for _ in range(1 if job.first_tick_only else int(60.0 / sim.dt)):
        d = pol.act(sim, novice(np.asarray(info.state)))
        record = record or d.beam
        if job.first_tick_only:
            break
        info = sim.step(d.applied)
        if info.outcome["phase"] == "parking" or info.done:
            break
    pol.close()
    sim.close()
    return {"end": np.asarray(info.state[:2], float), "candidate": candidate, "record": record}


def parking(
    n_regions: int = N_PARKING_REGIONS,
    attempts: int = PARKING_ATTEMPTS,
    workers: int = 2,
    shipped_attempts: int = SHIPPED_PARKING_ATTEMPTS,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-region entries, and the shipped default's beam spreads."""
    from server.sim.parking import N_CANDIDATES

    regions = parking_regions(n_regions)
    through = [cells_in(r) for r in regions]
    jobs: list[ParkingRun] = [ParkingRun("blended", seed) for seed in range(attempts)]
    for reg, thr in zip(regions, through, strict=True):
        for seed in range(attempts):
            jobs.append(ParkingRun("psn", seed, reg))
            if 0 < len(thr) < N_CANDIDATES:
                jobs.append(ParkingRun("psn", seed, reg, False))
    shipped_jobs = [ParkingRun("psn", seed, None, True, True) for seed in range(shipped_attempts)]
    results = _map(parking_attempt, jobs + shipped_jobs, workers)
    out = dict(zip(jobs, results[: len(jobs)], strict=True))
    blended_end = np.array([out[ParkingRun("blended", seed)]["end"] for seed in range(attempts)])
    entries = []
    for reg, thr in zip(regions, through, strict=True):
        psn = [out[ParkingRun("psn", seed, reg)] for seed in range(attempts)]
        fixed = [out[j] for j in jobs if j.region == reg and not j.adaptive_alpha]
        a = reg.inside_xy(np.array([v["end"] for v in psn])).astype(float)
        b = reg.inside_xy(blended_end).astype(float)
        diff, lo, hi = _paired_bootstrap(a, b)
        share_fixed = (
            float(reg.inside_xy(np.array([v["end"] for v in fixed])).mean()) if fixed else None
        )
        entries.append(
            {
                "task": "parking",
                "region": reg.label,
                "n_candidates": N_CANDIDATES,
                "candidates_through": len(thr),
                "share_psn": float(a.mean()),
                "share_blended": float(b.mean()),
                "diff": diff,
                "diff_ci95_low": lo,
                "diff_ci95_high": hi,
                "share_psn_fixed_alpha": share_fixed,
                "psn_chose_region": float(np.mean([v["candidate"] in thr for v in psn])),
                "through_ids": thr,
                "runs": len(a),
                "bounds": asdict(reg),
            }
        )
    records = [r["record"] for r in results[len(jobs) :]]
    shipped = {
        "parking_attempts": len(records),
        "parking_phi_spread_median": _spread([r.phi_mean for r in records]),
        "parking_distinct_candidates": len({r.chosen_id for r in records}),
    }
    return entries, shipped


# -- the benchmark -----------------------------------------------------------------------------


def must_show(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """Per task: the regions some but not all candidates pass through, and how many of them
    have PSN ahead of blended with the 95 % interval above zero."""
    out: dict[str, Any] = {}
    for task in ("racing", "parking"):
        mine = [e for e in entries if e["task"] == task]
        partial = [e for e in mine if 0 < e["candidates_through"] < e["n_candidates"]]
        out[f"{task}_regions"] = len(mine)
        out[f"{task}_partial_regions"] = len(partial)
        out[f"{task}_partial_regions_psn_ahead"] = sum(e["diff_ci95_low"] > 0 for e in partial)
    out["psn_ahead_in_every_partial_region"] = all(
        out[f"{t}_partial_regions"] > 0
        and out[f"{t}_partial_regions_psn_ahead"] == out[f"{t}_partial_regions"]
        for t in ("racing", "parking")
    )
    return out


def main(
    json_out: bool = False,
    *,
    racing_regions_n: int = N_RACING_REGIONS,
    racing_runs: int = RACING_RUNS,
    parking_regions_n: int = N_PARKING_REGIONS,
    parking_attempts: int = PARKING_ATTEMPTS,
    shipped_racing_s: float = SHIPPED_RACING_S,
    shipped_parking_attempts: int = SHIPPED_PARKING_ATTEMPTS,
    workers: int = 2,
) -> dict[str, Any]:
    """The benchmark; the keyword arguments make a reduced run (the tests)."""
    r_entries, r_shipped = racing(racing_regions_n, racing_runs, workers, shipped_racing_s)
    p_entries, p_shipped = parking(
        parking_regions_n, parking_attempts, workers, shipped_parking_attempts
    )
    entries = r_entries + p_entries
    rows = [
        {
            "task": e["task"],
            "region": e["region"],
            "through": f"{e['candidates_through']}/{e['n_candidates']}",
            "share_psn": e["share_psn"],
            "share_blended": e["share_blended"],
            "diff": e["diff"],
            "ci95": f"[{e['diff_ci95_low']:.3f}, {e['diff_ci95_high']:.3f}]",
            "psn_fixed_alpha": e["share_psn_fixed_alpha"],
            "psn_chose_region": e["psn_chose_region"],
        }
        for e in entries
    ]
    summary = {
        "region_seed": REGION_SEED,
        "racing_runs_per_region": racing_runs,
        "parking_attempts_per_region": parking_attempts,
        **must_show(entries),
        "regions": entries,
        **r_shipped,
        **p_shipped,
    }
    return emit("nudge", rows, summary, json_out)
