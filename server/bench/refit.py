"""`psnlab bench refit`: does a participant's refitted phi_zpd follow a learner whose learnable
region moves, where the study's frozen estimator does not?

A synthetic learner on PSN Park with a known truth: assistance gains them `GAIN` (the return's
units) in a region of the lap centred at c_k, a Gaussian of `WIDTH_M` along the track, and
nothing elsewhere; the region moves on by `STEP_M` every block of two trials (what they can just
not do alone moves as they learn). The population estimator is fitted, as a calibration study
would fit it, on a cohort whose region is where the learner's starts (c_0), then frozen. Each
trial gives `STATES` states at 10 Hz spread over the lap (the track frame: lateral offset,
heading and speed of a driver), one assisted (PSN practice) and one unassisted trial a block,
returns = a baseline that varies along the lap + the gain where assisted + noise.

After every block the refit (the study's code: `ZPDEstimator.posterior` on all of the
learner's trials so far, prior weight `PRIOR_WEIGHT` states) replaces the learner's estimator.
Per block the table gives, for the frozen and the refitted estimator, the correlation between
phi along the centreline and the learner's true gain, and how far phi's peak is from the true
centre. Seeded: the same figures every run."""

from __future__ import annotations

import numpy as np

from server.assist.zpd import LinearZPD
from server.bench.report import emit

GAIN = 30.0  # return gained by assistance at the region's centre (m of the 5 s window)
WIDTH_M = 60.0
STEP_M = 60.0
START_M = 400.0
BLOCKS = 8
STATES = 900  # a 90 s trial at 10 Hz
NOISE = 8.0
PRIOR_WEIGHT = 300.0
WINDOW = 1  # blocks of the windowed refit (zpd_refit.window_trials = 2)
SEED = 7


def _states(track: object, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n states spread over the lap in the track's frame, and their arc length s."""
    t = track  # a server.sim.track.Track
    idx = rng.integers(0, len(t.s), n)  # type: ignore[attr-defined]
    u = np.clip(rng.normal(0.0, 0.35, n), -0.95, 0.95)
    half = np.where(u > 0, t.w_left[idx], t.w_right[idx])  # type: ignore[attr-defined]
    xy = t.centerline[idx] + t.normal_left[idx] * (u * half)[:, None]  # type: ignore[attr-defined]
    st = np.zeros((n, 7))
    st[:, :2] = xy
    st[:, 2] = t.heading[idx] + rng.normal(0.0, 0.05, n)  # type: ignore[attr-defined]
    st[:, 3] = rng.uniform(20.0, 45.0, n)
    return st, t.s[idx]  # type: ignore[attr-defined]


def _gain(s: np.ndarray, centre: float, length: float) -> np.ndarray:
    d = (s - centre + length / 2) % length - length / 2
    return GAIN * np.exp(-0.5 * (d / WIDTH_M) ** 2)


def _baseline(s: np.ndarray, length: float) -> np.ndarray:
    return 150.0 + 20.0 * np.sin(2 * np.pi * s / length)


def _trial(
    track: object, rng: np.random.Generator, centre: float, assisted: bool
) -> tuple[np.ndarray, np.ndarray]:
    length = float(track.length)  # type: ignore[attr-defined]
    x, s = _states(track, rng, STATES)
    r = _baseline(s, length) + rng.normal(0.0, NOISE, len(s))
    if assisted:
        r = r + _gain(s, centre, length)
    return x, r


def _score(est: LinearZPD, centre: float) -> tuple[float, float]:
    """(correlation of phi with the true gain along the centreline at 35 m/s, distance of
    phi's peak from the true centre in m)."""
    t = est.track
    st = np.zeros((len(t.s), 7))
    st[:, :2], st[:, 2], st[:, 3] = t.centerline, t.heading, 35.0
    phi = est(st)
    truth = _gain(t.s, centre, t.length)
    corr = float(np.corrcoef(phi, truth)[0, 1]) if phi.std() > 0 else 0.0
    peak = float(t.s[int(np.argmax(phi))])
    err = abs((peak - centre + t.length / 2) % t.length - t.length / 2)
    return corr, float(err)


def run() -> list[dict[str, float]]:
    rng = np.random.default_rng(SEED)
    est = LinearZPD()
    track = est.track
    # the calibration cohort: 10 participants, one assisted and one unassisted trial each
    cohort = [_trial(track, rng, START_M, a) for _ in range(10) for a in (True, False)]
    xs = np.concatenate([x for (x, _), a in zip(cohort, [True, False] * 10, strict=True) if a])
    rs = np.concatenate([r for (_, r), a in zip(cohort, [True, False] * 10, strict=True) if a])
    xu = np.concatenate([x for (x, _), a in zip(cohort, [True, False] * 10, strict=True) if not a])
    ru = np.concatenate([r for (_, r), a in zip(cohort, [True, False] * 10, strict=True) if not a])
    frozen = est.fit(xs, rs, xu, ru)
    fits: dict[str, LinearZPD] = {"all": frozen, "window": frozen}
    own: dict[bool, list[tuple[np.ndarray, np.ndarray]]] = {True: [], False: []}
    rows = []
    for k in range(BLOCKS):
        centre = (START_M + k * STEP_M) % float(track.length)
        row: dict[str, float] = {"block": k, "centre_m": round(centre, 1)}
        for name, e in (("frozen", frozen), ("refit", fits["all"]), ("window", fits["window"])):
            corr, err = _score(e, centre)
            row[f"corr_{name}"], row[f"peak_err_{name}_m"] = round(corr, 3), round(err, 1)
        rows.append(row)
        for assisted in (True, False):  # this block's practice, then the refit (UpdateZPD)
            own[assisted].append(_trial(track, rng, centre, assisted))
        for name, last in (("all", 0), ("window", -WINDOW)):
            sa, ua = own[True][last:], own[False][last:]
            fits[name] = frozen.posterior(
                np.concatenate([x for x, _ in sa]),
                np.concatenate([r for _, r in sa]),
                np.concatenate([x for x, _ in ua]),
                np.concatenate([r for _, r in ua]),
                prior_weight=PRIOR_WEIGHT,
            )
    return rows


def main(json_out: bool = False) -> None:
    rows = run()
    later = rows[1:]  # block 0: both are the population's, nothing refitted yet
    summary: dict[str, object] = {"blocks": len(rows)}
    for name in ("frozen", "refit", "window"):
        summary[f"mean_corr_{name}"] = round(float(np.mean([r[f"corr_{name}"] for r in later])), 3)
        summary[f"mean_peak_err_{name}_m"] = round(
            float(np.mean([r[f"peak_err_{name}_m"] for r in later])), 1
        )
    summary.update(prior_weight=PRIOR_WEIGHT, step_m=STEP_M, width_m=WIDTH_M, seed=SEED)
    emit("refit", rows, summary, json_out)
