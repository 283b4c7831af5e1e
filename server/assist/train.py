"""Training phi_zpd from recorded trials (Algorithm 1's UpdateZPD, offline as in Section 5).

The core is pure (DataFrames in, an estimator and its quality report out) so that the
`psnlab zpd train` command, the dashboard, the refits during a study and the tests share it;
the database is reached by the study layer (server/study/estimators.py).

Labels ("the return that followed each state"):
- racing: the distance driven in the next `WINDOW_S` seconds minus `COLLISION_PENALTY_M` per
  collision onset in that window — a local return, so that the learnability of a corner is not
  swamped by how much of the lap remains;
- parking: one state per trial, where its approach ended (the trial's first sample: calibration
  trials start from the start-of-parking candidates), labelled minus the parking time; a failed
  trial counts as the protocol's time limit, the one failure penalty the analysis uses too
  (`Protocol.failure_penalty_s`).

The training set follows the paper: rho_ua from unassisted trials (`none`), rho_sa from
trials at a fixed assistance level (`blended`); PSN's trials run at a varying alpha' and feed
rho_sa only when asked for (`include_psn`).

Quality (`quality_report`): the held-out error of rho_sa and rho_ua by cross-validation with
folds of whole participants (a participant's states are correlated: folds by sample would
report a participant's own noise as generalisation), R^2, the states and participants behind
each model and the share of states with phi > 0. Training refuses (`TooLittleData`) when a
model has fewer than two participants, or fewer states than it has parameters (racing)."""

from __future__ import annotations

import datetime as dt
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from server.assist.zpd import LinearZPD, TableZPD, ZPDEstimator

WINDOW_S = 5.0
COLLISION_PENALTY_M = 100.0
SUBSAMPLE = 6  # keep every 6th tick (10 Hz) of racing trials: neighbours are near copies
MIN_PARTICIPANTS = 2  # per model: cross-validation by participant needs two
MIN_PARKING_ATTEMPTS = 4  # per model
CV_FOLDS = 5


class TooLittleData(ValueError):
    """The trials cannot fit a model: the message says which and why; nothing is stored."""


@dataclass(frozen=True)
class Dataset:
    """One condition's training data: states (N, 7), the return after each, and the
    participant each state came from."""

    states: np.ndarray
    returns: np.ndarray
    groups: np.ndarray

    @staticmethod
    def empty() -> Dataset:
        return Dataset(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int))

    def __len__(self) -> int:
        return len(self.returns)

    def participants(self) -> int:
        return len(set(self.groups.tolist()))

    def where(self, keep: np.ndarray) -> Dataset:
        return Dataset(self.states[keep], self.returns[keep], self.groups[keep])


def states_from_samples(samples: pd.DataFrame) -> np.ndarray:
    """The vehicle-state columns (N, 7) of recorded samples; the estimators use position, yaw
    and speed |(vx, vy)|, which does not depend on the frame the velocity was stored in."""
    s = np.zeros((len(samples), 7))
    for i, c in enumerate(("x", "y", "yaw", "vx", "vy", "yaw_rate")):
        s[:, i] = samples[c].to_numpy(float)
    return s


def assisted_modes(include_psn: bool = False) -> tuple[str, ...]:
    """The modes whose trials feed rho_sa: fixed-alpha blended, and PSN's only when asked.
    blended_matched's alpha varies (drawn from PSN's alpha'), so it never feeds the fit."""
    return ("blended", "psn") if include_psn else ("blended",)


def _split(trials: pd.DataFrame, include_psn: bool) -> tuple[set[int], set[int]]:
    mode = trials.set_index("trial_id")["assistance"]
    unknown = set(mode) - {"none", "blended", "blended_matched", "psn"}
    if unknown:
        raise ValueError(f"trials with unknown assistance modes: {sorted(unknown)}")
    sa = set(mode.index[mode.isin(assisted_modes(include_psn))])
    ua = set(mode.index[mode == "none"])
    return sa, ua


def racing_returns(trial: pd.DataFrame) -> np.ndarray:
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


def _participant_of(trials: pd.DataFrame) -> dict[int, int]:
    if "participant_id" in trials:
        return {int(a): int(b) for a, b in zip(trials.trial_id, trials.participant_id, strict=True)}
    return {int(t): int(t) for t in trials.trial_id}  # no participants given: one per trial


def racing_datasets(
    trials: pd.DataFrame, samples: pd.DataFrame, include_psn: bool = False
) -> tuple[Dataset, Dataset]:
    """(assisted, unassisted) states every `SUBSAMPLE` ticks with their local returns."""
    sa_ids, ua_ids = _split(trials, include_psn)
    who = _participant_of(trials)
    out: dict[bool, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {True: [], False: []}
    for tid, tr in samples.sort_values(["trial_id", "tick"]).groupby("trial_id", sort=False):
        tid = int(tid)
        if tid not in sa_ids and tid not in ua_ids or len(tr) < 2:
            continue
        x = states_from_samples(tr)[::SUBSAMPLE]
        r = racing_returns(tr)[::SUBSAMPLE]
        out[tid in sa_ids].append((x, r, np.full(len(r), who[tid])))
    return _joined(out[True]), _joined(out[False])


def _joined(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> Dataset:
    if not parts:
        return Dataset.empty()
    return Dataset(*(np.concatenate([p[i] for p in parts]) for i in range(3)))


def parking_time(metrics: dict[str, Any] | None, failure_penalty_s: float) -> float:
    """A parking attempt's time; a failed one counts as `failure_penalty_s`."""
    m = metrics or {}
    t = m.get("parking_time_s")
    if not m.get("success", t is not None) or t is None or not np.isfinite(t):
        return float(failure_penalty_s)
    return float(t)


def parking_datasets(
    trials: pd.DataFrame,
    samples: pd.DataFrame,
    failure_penalty_s: float,
    include_psn: bool = False,
) -> tuple[Dataset, Dataset]:
    """(assisted, unassisted): one state per attempt, where its approach ended."""
    sa_ids, ua_ids = _split(trials, include_psn)
    who = _participant_of(trials)
    first = samples.sort_values(["trial_id", "tick"]).groupby("trial_id", sort=False).head(1)
    ret = {
        int(r.trial_id): -parking_time(r.metrics, failure_penalty_s) for r in trials.itertuples()
    }
    out: dict[bool, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {True: [], False: []}
    for tid, st in zip(first["trial_id"], states_from_samples(first), strict=True):
        tid = int(tid)
        if tid in sa_ids or tid in ua_ids:
            out[tid in sa_ids].append((st[None, :], np.array([ret[tid]]), np.array([who[tid]])))
    return _joined(out[True]), _joined(out[False])


def datasets(
    task: str,
    trials: pd.DataFrame,
    samples: pd.DataFrame,
    failure_penalty_s: float,
    include_psn: bool = False,
) -> tuple[Dataset, Dataset]:
    if task == "racing":
        return racing_datasets(trials, samples, include_psn)
    if task == "parking":
        return parking_datasets(trials, samples, failure_penalty_s, include_psn)
    raise ValueError(f"unknown task {task!r}: use racing or parking")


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
    norm: str = "affine",
) -> ZPDEstimator:
    if task == "racing":
        return LinearZPD().fit(sa, rsa, ua, rua, norm=norm)
    if task == "parking":
        return (table or parking_grid()).fit(sa, rsa, ua, rua, norm=norm)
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


def check_enough(task: str, sa: Dataset, ua: Dataset) -> None:
    """Refuse data that cannot fit both models (TooLittleData names the model and the need)."""
    need = 6 + LinearZPD.N_LOCAL * LinearZPD().n_bumps if task == "racing" else MIN_PARKING_ATTEMPTS
    unit = "states" if task == "racing" else "attempts"
    for name, d, modes in (("rho_sa", sa, "assisted (blended)"), ("rho_ua", ua, "unassisted")):
        if d.participants() < MIN_PARTICIPANTS or len(d) < need:
            raise TooLittleData(
                f"{name} has {len(d)} {unit} from {d.participants()} participant(s) of "
                f"{modes} trials; it needs at least {need} {unit} from "
                f"{MIN_PARTICIPANTS} participants"
            )


def _fold_of(groups: np.ndarray, folds: int, seed: int = 0) -> dict[int, int]:
    people = sorted(set(groups.tolist()))
    order = np.random.default_rng(seed).permutation(len(people))
    return {people[j]: i % folds for i, j in enumerate(order)}


def _errors(y: np.ndarray, pred: np.ndarray) -> dict[str, float | None]:
    if len(y) == 0:
        return {"rmse": None, "r2": None, "n": 0}
    sse = float(((y - pred) ** 2).sum())
    sst = float(((y - y.mean()) ** 2).sum())
    return {
        "rmse": float(np.sqrt(sse / len(y))),
        "r2": 1.0 - sse / sst if sst > 0 else None,
        "n": len(y),
    }


def cross_validate(task: str, sa: Dataset, ua: Dataset, folds: int = CV_FOLDS) -> dict[str, Any]:
    """Held-out error of rho_sa and rho_ua, folds of whole participants: each fold's
    participants are predicted by the models fitted on everyone else."""
    people = np.concatenate([sa.groups, ua.groups])
    k = min(folds, len(set(people.tolist())))
    fold = _fold_of(people, k)
    pred = {True: np.full(len(sa), np.nan), False: np.full(len(ua), np.nan)}
    for f in range(k):
        in_sa = np.array([fold[g] == f for g in sa.groups.tolist()], bool)
        in_ua = np.array([fold[g] == f for g in ua.groups.tolist()], bool)
        train_sa, train_ua = sa.where(~in_sa), ua.where(~in_ua)
        if len(train_sa) == 0 or len(train_ua) == 0:
            continue  # this fold held out every participant of one condition
        try:
            est = fit_estimator(task, *_arrays(train_sa, train_ua))
        except ValueError:
            continue
        if in_sa.any():
            pred[True][in_sa] = est.rho(sa.states[in_sa], True)
        if in_ua.any():
            pred[False][in_ua] = est.rho(ua.states[in_ua], False)
    out: dict[str, Any] = {"folds": k, "grouped_by": "participant"}
    for name, d, assisted in (("rho_sa", sa, True), ("rho_ua", ua, False)):
        ok = np.isfinite(pred[assisted])
        out[name] = {
            **_errors(d.returns[ok], pred[assisted][ok]),
            "states": len(d),
            "participants": d.participants(),
        }
    return out


def _arrays(sa: Dataset, ua: Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return sa.states, sa.returns, ua.states, ua.returns


def quality_report(task: str, est: ZPDEstimator, sa: Dataset, ua: Dataset) -> dict[str, Any]:
    """What a lab checks before it trusts an estimator (module docstring)."""
    phi = est(np.concatenate([sa.states, ua.states]))
    return {
        **cross_validate(task, sa, ua),
        "phi_positive_share": float((phi > 0).mean()),
        "phi_quantiles": {str(q): float(np.quantile(phi, q / 100)) for q in (5, 25, 50, 75, 95)},
        "normalisation": est.norm.to_dict() if est.norm is not None else None,
    }


def train_from_frames(
    task: str,
    trials: pd.DataFrame,
    samples: pd.DataFrame,
    failure_penalty_s: float,
    include_psn: bool = False,
    norm: str = "affine",
) -> tuple[ZPDEstimator, dict[str, Any], dict[str, Any]]:
    """trials: columns trial_id, participant_id, assistance, metrics (dict); samples: the
    storage columns. Returns (estimator, provenance, quality report); TooLittleData when the
    trials cannot fit both models."""
    if trials.empty:
        raise TooLittleData("no completed trials to train from")
    sa, ua = datasets(task, trials, samples, failure_penalty_s, include_psn)
    check_enough(task, sa, ua)
    est = fit_estimator(task, *_arrays(sa, ua), norm=norm)
    report = quality_report(task, est, sa, ua)
    provenance = {
        "source": "trained",
        "trials": sorted(int(t) for t in trials["trial_id"]),
        "n_assisted_states": len(sa),
        "n_unassisted_states": len(ua),
        "n_assisted_participants": sa.participants(),
        "n_unassisted_participants": ua.participants(),
        "trained_at": dt.datetime.now(dt.UTC).isoformat(),
        "code_version": code_version(),
        "options": {
            "include_psn": include_psn,
            "failure_penalty_s": failure_penalty_s,
            "norm": norm,
        },
        "labels": f"racing: {WINDOW_S:g} s distance - {COLLISION_PENALTY_M:g} m/collision"
        if task == "racing"
        else f"parking: -parking time (failure = {failure_penalty_s:g} s)",
    }
    return est, provenance, report


def refit_from_frames(
    prior: ZPDEstimator,
    task: str,
    trials: pd.DataFrame,
    samples: pd.DataFrame,
    failure_penalty_s: float,
    prior_weight: float,
) -> tuple[ZPDEstimator, dict[str, Any]]:
    """One learner's refit on top of the population estimator (Algorithm 1's UpdateZPD): all
    of their assisted trials (PSN's included: in a PSN arm they are the assisted ones) and
    unassisted ones. Returns the estimator and the counts it rests on."""
    sa, ua = datasets(task, trials, samples, failure_penalty_s, include_psn=True)
    est = prior.posterior(*_arrays(sa, ua), prior_weight=prior_weight)
    counts = {"n_assisted_states": len(sa), "n_unassisted_states": len(ua)}
    return est, counts


def trials_frame(trials: list[Any]) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "trial_id": [t.id for t in trials],
            "participant_id": [t.participant_id for t in trials],
            "assistance": [t.assistance for t in trials],
            "metrics": [t.metrics for t in trials],
        }
    )
