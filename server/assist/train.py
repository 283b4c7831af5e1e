"""Training phi_zpd from recorded trials (Algorithm 1's UpdateZPD, offline as in Section 5).

The core is pure (DataFrames in, an estimator out) so that the default estimators, the tests and
the `psnlab zpd train` command share it; `train_from_study` is the thin database wrapper, which
reads trials only through the storage layer's public functions.

Labels ("the return that followed each state"):
- racing: the distance driven in the next `WINDOW_S` seconds minus `COLLISION_PENALTY_M` per
  collision onset in that window — a local return, so that the learnability of a corner is not
  swamped by how much of the lap remains;
- parking: one state per trial, where its approach ended (the trial's first sample: calibration
  trials start from the start-of-parking candidates), labelled minus the parking time; a failed
  trial counts as `FAILED_PARKING_S`.
Trials under `none` give rho_ua; under `blended` or `psn`, rho_sa."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from server.assist.zpd import LinearZPD, TableZPD, ZPDEstimator, default_path

WINDOW_S = 5.0
COLLISION_PENALTY_M = 100.0
SUBSAMPLE = 6  # keep every 6th tick (10 Hz) of racing trials: neighbours are near copies
FAILED_PARKING_S = 120.0
ASSISTED = ("blended", "psn")


def states_from_samples(samples: pd.DataFrame) -> np.ndarray:
    """The vehicle-state columns (N, 7) of recorded samples; the estimators use position, yaw
    and speed |(vx, vy)|, which does not depend on the frame the velocity was stored in."""
    s = np.zeros((len(samples), 7))
    for i, c in enumerate(("x", "y", "yaw", "vx", "vy", "yaw_rate")):
        s[:, i] = samples[c].to_numpy(float)
    return s


def _split(trials: pd.DataFrame) -> tuple[set[int], set[int]]:
    if trials.empty:
        raise ValueError("no recorded trials to train from")
    mode = trials.set_index("trial_id")["assistance"]
    unknown = set(mode) - {"none", *ASSISTED}
    if unknown:
        raise ValueError(f"trials with unknown assistance modes: {sorted(unknown)}")
    sa = set(mode.index[mode.isin(ASSISTED)])
    ua = set(mode.index[mode == "none"])
    if not sa or not ua:
        raise ValueError(f"need assisted and unassisted trials, got {len(sa)} and {len(ua)}")
    return sa, ua


def racing_returns(trial: pd.DataFrame, dt_s: float | None = None) -> np.ndarray:
    """Local return after each sample of one trial (ordered by tick)."""
    t = trial["t"].to_numpy(float)
    step = np.diff(t, prepend=t[0])
    speed = np.hypot(trial["vx"].to_numpy(float), trial["vy"].to_numpy(float))
    dist = np.concatenate([[0.0], np.cumsum(speed[1:] * step[1:])])
    coll = np.cumsum(trial["collision"].to_numpy(bool).astype(float))
    j = np.searchsorted(t, t + WINDOW_S, side="right") - 1
    # a window cut by the trial's end is scaled up, so an early finish is not a low return
    span = np.maximum(t[j] - t, 1e-6)
    scale = np.where(span > 0.5, WINDOW_S / span, 1.0)
    return (dist[j] - dist) * scale - COLLISION_PENALTY_M * (coll[j] - coll)


def racing_dataset(
    trials: pd.DataFrame, samples: pd.DataFrame
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    sa_ids, ua_ids = _split(trials)
    out: dict[bool, tuple[list[np.ndarray], list[np.ndarray]]] = {True: ([], []), False: ([], [])}
    for tid, tr in samples.sort_values(["trial_id", "tick"]).groupby("trial_id", sort=False):
        if tid not in sa_ids and tid not in ua_ids or len(tr) < 2:
            continue
        r = racing_returns(tr)
        x = states_from_samples(tr)
        out[tid in sa_ids][0].append(x[::SUBSAMPLE])
        out[tid in sa_ids][1].append(r[::SUBSAMPLE])
    if not out[True][0] or not out[False][0]:
        raise ValueError("the trials have no samples in one of the two conditions")
    return (
        np.concatenate(out[True][0]),
        np.concatenate(out[True][1]),
        np.concatenate(out[False][0]),
        np.concatenate(out[False][1]),
    )


def parking_time(metrics: dict[str, Any] | None) -> float:
    m = metrics or {}
    t = m.get("parking_time_s")
    if not m.get("success", t is not None) or t is None or not np.isfinite(t):
        return FAILED_PARKING_S
    return float(t)


def parking_dataset(
    trials: pd.DataFrame, samples: pd.DataFrame
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    sa_ids, ua_ids = _split(trials)
    first = samples.sort_values(["trial_id", "tick"]).groupby("trial_id", sort=False).head(1)
    first = first.set_index("trial_id")
    ret = {int(r.trial_id): -parking_time(r.metrics) for r in trials.itertuples()}
    xs, rs, xu, ru = [], [], [], []
    for tid, row in first.iterrows():
        st = states_from_samples(row.to_frame().T)[0]
        if tid in sa_ids:
            xs.append(st)
            rs.append(ret[tid])
        elif tid in ua_ids:
            xu.append(st)
            ru.append(ret[tid])
    if not xs or not xu:
        raise ValueError("the trials have no samples in one of the two conditions")
    return np.array(xs), np.array(rs), np.array(xu), np.array(ru)


def parking_grid() -> TableZPD:
    """The discretised approach region as a table: one cell per start-of-parking candidate
    (`server/sim/parking.py`: 1.5 m along the street by 0.4 m across), and open-ended cells
    around them, so that every approach state has an estimate (the nearest cell with data in
    both conditions). Heading is not binned: every candidate is parallel to the curb."""
    from server.sim import parking

    def edges(centres: tuple[float, ...], step: float, lo: float, hi: float) -> np.ndarray:
        c = np.asarray(centres, float)
        inner = np.concatenate([c - step / 2, [c[-1] + step / 2]])
        return np.concatenate([[lo], inner, [hi]])

    ex = edges(parking.CANDIDATE_X, parking.CELL_X, -60.0, 60.0)
    ey = edges(parking.CANDIDATE_Y, parking.CELL_Y, -5.0, 25.0)
    return TableZPD([ex, ey], (0, 1))


def fit_estimator(
    task: str,
    sa: np.ndarray,
    rsa: np.ndarray,
    ua: np.ndarray,
    rua: np.ndarray,
    table: TableZPD | None = None,
) -> ZPDEstimator:
    if task == "racing":
        return LinearZPD().fit(sa, rsa, ua, rua)
    if task == "parking":
        return (table or parking_grid()).fit(sa, rsa, ua, rua)
    raise ValueError(f"unknown task {task!r}: use racing or parking")


def code_version() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def train_from_frames(
    task: str, trials: pd.DataFrame, samples: pd.DataFrame
) -> tuple[ZPDEstimator, dict[str, Any]]:
    """trials: columns trial_id, assistance, metrics (dict); samples: the storage columns."""
    data = (racing_dataset if task == "racing" else parking_dataset)(trials, samples)
    est = fit_estimator(task, *data)
    provenance = {
        "trials": sorted(int(t) for t in trials["trial_id"]),
        "n_assisted_states": len(data[0]),
        "n_unassisted_states": len(data[2]),
        "trained_at": dt.datetime.now(dt.UTC).isoformat(),
        "code_version": code_version(),
        "labels": "racing: 5 s distance - 100 m/collision"
        if task == "racing"
        else "parking: -parking time (fail = 120 s)",
    }
    return est, provenance


def trials_frame(trials: list[Any]) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "trial_id": [t.id for t in trials],
            "assistance": [t.assistance for t in trials],
            "metrics": [t.metrics for t in trials],
        }
    )


def write_default(task: str, est: ZPDEstimator, provenance: dict[str, Any]) -> Path:
    """Write `est` as the estimator shipped in the repository for `task` (zpd.default_path)."""
    path = default_path(task)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(
            {"estimator": est.to_dict(), "provenance": provenance},
            default=lambda o: float(o) if isinstance(o, np.floating) else str(o),
        )
    )
    return path


def train_from_study(study_id: int, task: str, export_default: bool = False) -> int:
    """`psnlab zpd train`: fit on a study's calibration trials, store the next version (and,
    with `export_default`, ship it as the repository's default for the task)."""
    from server.storage import db, repo
    from server.storage.models import Study

    if task not in ("racing", "parking"):
        raise ValueError(f"unknown task {task!r}: use racing or parking")
    with db.session_scope() as session:
        trials = repo.calibration_trials(session, study_id, task)
        tf = trials_frame(trials)
        samples = repo.samples_frame(session, [int(t) for t in tf["trial_id"]])
        est, prov = train_from_frames(task, tf, samples)
        prov = {**prov, "study_id": study_id}
        version = repo.save_zpd_artifact(
            session, task, est.kind, est.to_dict(), prov, study_id=study_id
        )
        # trials were found, so the study exists
        study = session.get(Study, study_id)
        assert study is not None
        source = f"study {study_id} ({study.name}), `psnlab zpd train`"
    print(
        f"stored phi_zpd estimator for {task}: version {version} ({est.kind}, "
        f"{prov['n_assisted_states']} assisted / {prov['n_unassisted_states']} unassisted "
        f"states from {len(prov['trials'])} trials)"
    )
    if export_default:
        path = write_default(task, est, {**prov, "source": source, "version": version})
        print(f"wrote the shipped default {path}")
    return version
