"""`psnlab bench nudge`: does PSN nudge, and do its shipped estimators let it choose?

Planted-phi check of the mechanism (Section 3, Eq. 2): PSN is given a phi_zpd that is 1 in one
known region and 0 elsewhere, a region that blended's own expert line does not pass through.
The same seeded scripted novice drives under `psn` and under `blended` (alpha = 0.8, the
protocols' value) many times, and we count how much more of its time (racing) or of its
attempts (parking) it spends in the planted region under PSN. If PSN's beam, its J and its
choice work, the difference is positive; its 95 % confidence interval is a bootstrap over runs.

- Racing: the region is a 3 m wide tube around another expert lap through the corner where
  that lap is farthest from blended's lap (over 80 m of track); each run starts 150 m before it
  at 20 m/s and lasts 12 s. The novice follows the centreline at 80 % of the expert laps'
  slowest speed there, with a seeded steering wobble and a reaction lag.
- Parking: the region is one cell of the approach region (the far one, (11.5, 4.3) m; blended
  goes to the textbook start (8.5, 3.5) m); an attempt counts when its approach ends (the car
  stops beside the gap) inside the cell. The novice drives down the lane at 4 m/s and brakes
  where it believes it should, at a seeded x along the gap.

With the shipped defaults (server/assist/data) it reports what the beam looks like in practice:
the median spread (max - min over the beam) of each term of J per decision, and how many
distinct candidates were chosen (racing: 40 s of the novice under PSN from the start line;
parking: 16 attempts, each sampling its own B = 8 cells)."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.bench.report import emit

ALPHA = 0.8  # the protocols' assistance level (racing.yaml, parking.yaml)
RACING_RUNS = 16
RACING_SECONDS = 12.0
PARKING_ATTEMPTS = 24
PLANTED_CELL = 17  # (11.5, 4.3): the far corner of the approach region
TUBE_M = 1.5  # half-width of the planted racing region


class PlantedZPD:
    """phi = 1 where `inside(states)` is True, 0 elsewhere (an estimator's call interface)."""

    def __init__(self, inside: Any) -> None:
        self.inside = inside

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.inside(np.atleast_2d(np.asarray(states, float))).astype(float)


def _bootstrap_diff(
    a: np.ndarray, b: np.ndarray, n: int = 4000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(a) - mean(b) and its 95 % percentile bootstrap interval."""
    rng = np.random.default_rng(seed)
    da = rng.choice(a, (n, len(a))).mean(1) - rng.choice(b, (n, len(b))).mean(1)
    return float(a.mean() - b.mean()), float(np.percentile(da, 2.5)), float(np.percentile(da, 97.5))


def _spread(values: list[tuple[float, ...]]) -> float:
    return float(np.median([max(v) - min(v) for v in values])) if values else float("nan")


# -- racing ------------------------------------------------------------------------------------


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
    around another lap over the 80 m where it is farthest from blended's lap."""
    from server.control.racing_expert import prepared_lines

    tr = task.track
    lines = prepared_lines(task, 1.5)
    times = [float(np.asarray(e)[-1, 0]) for e in task.expert_trajectories]
    blended_line = int(np.argmin(times))  # RacingExpert's default: the fastest lap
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


def _racing_run(
    mode: str, phi: Any, seed: int, s_start: float | None, seconds: float
) -> tuple[float, list[Any]]:
    """Share of ticks in `phi`'s region (if planted) and the beam records of one run."""
    from server.assist.policy import make_policy
    from server.sim.racing import RacingTask
    from server.sim.simulation import Simulation

    task = RacingTask()
    sim = Simulation(task, seed=seed)
    pol = make_policy(mode, task, {"alpha": ALPHA, "seed": seed})
    if phi is not None:
        pol.phi_zpd = phi
    opts = None if s_start is None else {"s": s_start, "speed": 20.0}
    info = sim.reset(seed=seed, options=opts)
    pol.reset(sim)
    novice = CentrelineNovice(task, seed, sim.dt)
    inside, records = 0, []
    n = int(seconds / sim.dt)
    for _ in range(n):
        d = pol.act(sim, novice(np.asarray(info.state)))
        if d.beam is not None:
            records.append(d.beam)
        info = sim.step(d.applied)
        if phi is not None:
            inside += int(phi(np.asarray(info.state)[None, :])[0] > 0.5)
        if info.done:
            break
    pol.close()
    sim.close()
    return inside / n, records


def racing() -> dict[str, Any]:
    from server.assist.zpd import load_default
    from server.sim.racing import RacingTask

    task = RacingTask()
    inside, s0, lap = racing_region(task)
    planted = PlantedZPD(inside)
    start = (s0 - 150.0) % task.track.length
    share = {
        m: np.array(
            [_racing_run(m, planted, seed, start, RACING_SECONDS)[0] for seed in range(RACING_RUNS)]
        )
        for m in ("psn", "blended")
    }
    gain, lo, hi = _bootstrap_diff(share["psn"], share["blended"])
    _, records = _racing_run("psn", load_default("racing"), 0, None, 40.0)
    return {
        "racing_planted_lap": lap,
        "racing_planted_s_m": s0,
        "racing_share_psn": float(share["psn"].mean()),
        "racing_share_blended": float(share["blended"].mean()),
        "racing_planted_gain": gain,
        "racing_planted_ci_low": lo,
        "racing_planted_ci_high": hi,
        "racing_decisions": len(records),
        "racing_phi_spread_median": _spread([r.phi_mean for r in records]),
        "racing_r_spread_median": _spread([r.reward for r in records]),
        "racing_distinct_candidates": len({r.chosen_id for r in records}),
    }


# -- parking -----------------------------------------------------------------------------------


def _parking_novice(seed: int) -> Any:
    from server.sim.parking import LANE1_Y

    x_stop = np.random.default_rng(seed + 101).uniform(3.0, 14.0)

    def control(state: np.ndarray) -> np.ndarray:
        steer = np.clip(-0.4 * (state[1] - LANE1_Y) - 1.2 * state[2], -1.0, 1.0)
        v_target = 4.0 if state[0] < x_stop else 0.0
        a = 0.5 * (v_target - state[3])
        return np.array([steer, np.clip(a, 0, 1), np.clip(-a, 0, 1)])

    return control


def _parking_attempt(mode: str, phi: Any, seed: int) -> tuple[np.ndarray, Any]:
    """The approach's end state (x, y) of one attempt, and the PSN beam record (or None)."""
    from server.assist.policy import make_policy
    from server.sim.parking import ParkingTask
    from server.sim.simulation import Simulation

    task = ParkingTask()
    sim = Simulation(task, seed=seed)
    pol = make_policy(mode, task, {"alpha": ALPHA, "nmpc_sync": True, "seed": 0})
    if phi is not None:
        pol.phi_zpd = phi
    info = sim.reset(seed=seed, options={"start": "in_distribution"})
    pol.reset(sim)
    novice = _parking_novice(seed)
    record = None
    for _ in range(int(60.0 / sim.dt)):
        d = pol.act(sim, novice(np.asarray(info.state)))
        record = record or d.beam
        info = sim.step(d.applied)
        if info.outcome["phase"] == "parking" or info.done:
            break
    pol.close()
    sim.close()
    return np.asarray(info.state[:2], float), record


def parking() -> dict[str, Any]:
    from server.assist.zpd import load_default
    from server.sim import parking as pk

    cx, cy = pk.ParkingTask().parking_start_candidates[PLANTED_CELL, :2]

    def inside(states: np.ndarray) -> np.ndarray:
        return (np.abs(states[:, 0] - cx) <= pk.CELL_X / 2) & (
            np.abs(states[:, 1] - cy) <= pk.CELL_Y / 2
        )

    planted = PlantedZPD(inside)
    hits = {
        m: np.array(
            [
                float(inside(_parking_attempt(m, planted, seed)[0][None, :])[0])
                for seed in range(PARKING_ATTEMPTS)
            ]
        )
        for m in ("psn", "blended")
    }
    gain, lo, hi = _bootstrap_diff(hits["psn"], hits["blended"])
    # with the shipped default: the choice only (the beam is drawn at the attempt's start)
    default = load_default("parking")
    records = []
    for seed in range(16):
        from server.assist.policy import make_policy
        from server.sim.simulation import Simulation

        sim = Simulation(pk.ParkingTask(), seed=seed)
        pol = make_policy("psn", "parking", {"nmpc_sync": True})
        pol.phi_zpd = default
        sim.reset(seed=seed)
        pol.reset(sim)
        beam = pol.act(sim, np.zeros(3)).beam
        assert beam is not None  # PSN reports the beam it drew at reset on the first tick
        records.append(beam)
        pol.close()
        sim.close()
    return {
        "parking_planted_cell": PLANTED_CELL,
        "parking_share_psn": float(hits["psn"].mean()),
        "parking_share_blended": float(hits["blended"].mean()),
        "parking_planted_gain": gain,
        "parking_planted_ci_low": lo,
        "parking_planted_ci_high": hi,
        "parking_attempts": len(records),
        "parking_phi_spread_median": _spread([r.phi_mean for r in records]),
        "parking_distinct_candidates": len({r.chosen_id for r in records}),
    }


def main(json_out: bool = False) -> dict[str, Any]:
    r, p = racing(), parking()
    rows = [
        {
            "task": "racing",
            "planted_share_psn": r["racing_share_psn"],
            "planted_share_blended": r["racing_share_blended"],
            "gain": r["racing_planted_gain"],
            "ci_low": r["racing_planted_ci_low"],
            "ci_high": r["racing_planted_ci_high"],
            "phi_spread_median": r["racing_phi_spread_median"],
            "distinct_candidates": r["racing_distinct_candidates"],
        },
        {
            "task": "parking",
            "planted_share_psn": p["parking_share_psn"],
            "planted_share_blended": p["parking_share_blended"],
            "gain": p["parking_planted_gain"],
            "ci_low": p["parking_planted_ci_low"],
            "ci_high": p["parking_planted_ci_high"],
            "phi_spread_median": p["parking_phi_spread_median"],
            "distinct_candidates": p["parking_distinct_candidates"],
        },
    ]
    return emit("nudge", rows, {**r, **p}, json_out)
