"""A generated study with a known answer, written into a real database through the storage
layer: for tests, the notebook, the report's demo and `psnlab bench analysis`.

Each participant p of condition c gets, per metric m, a personal level L_pm (the baseline
performance) and a personal learning gain G_pm ~ N(gains[c][m], gain_sd * noise). Baseline trials
score L_pm (+ trial noise), evaluation trials L_pm - G_pm for lower-is-better metrics and
L_pm + G_pm for success (+ trial noise), so the mean learning gain of condition c is
gains[c][m] and, with noise=0, every participant's gain is exactly gains[c][m]. Practice trials
have Poisson(practice_collisions[c]) collisions (exactly that mean with noise=0): the safety
answer. One participant per study and one trial per participant are excluded with an absurd
outlier, so an analysis that forgets the exclusions gets the wrong answer.

Samples are shaped like driving (the car follows the track or the parking approach at the
logged speed, with phi_zpd high at the tight turn / in front of the spot) but are not the
sources of the stored metrics."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Engine, func, insert, select

from analysis.world import racing_track
from server.config import ROOT
from server.storage.models import SAMPLE_COLUMNS, Base
from server.storage.samples import write_rows
from server.study.protocol import load_protocol, protocol_hash

LOWER_IS_BETTER = ("lap_time_s", "dtw", "jerk", "collisions", "parking_time_s")

GAINS: dict[str, dict[str, dict[str, float]]] = {
    # Shaped like the paper's Figs. 3 and 4 (Section 5): larger = stronger learning.
    "racing": {
        "none": {"lap_time_s": 10.0, "dtw": 2.0, "jerk": 0.3, "collisions": 1.0},
        "blended": {"lap_time_s": 1.0, "dtw": 1.0, "jerk": 0.2, "collisions": 0.0},
        "psn": {"lap_time_s": 5.0, "dtw": 6.0, "jerk": 1.0, "collisions": 1.0},
    },
    "parking": {
        "none": {"parking_time_s": 2.0, "collisions": 0.0, "success": 0.0},
        "blended": {"parking_time_s": 1.0, "collisions": 0.0, "success": 0.0},
        "psn": {"parking_time_s": 4.0, "collisions": 1.0, "success": 0.5},
    },
}
GAINS_OOD: dict[str, dict[str, float]] = {  # parking, out-of-distribution evaluation
    "none": {"parking_time_s": 1.0, "collisions": 0.0, "success": 0.0},
    "blended": {"parking_time_s": 0.5, "collisions": 0.0, "success": 0.0},
    "psn": {"parking_time_s": 8.0, "collisions": 1.0, "success": 0.5},
}
PRACTICE_COLLISIONS = {
    "racing": {"none": 4.0, "blended": 1.0, "psn": 2.0},
    "parking": {"none": 2.0, "blended": 0.5, "psn": 1.0},
}
LEVEL = {
    "lap_time_s": 150.0,
    "dtw": 40.0,
    "jerk": 5.0,
    "collisions": 3.0,
    "parking_time_s": 40.0,
    "success": 0.5,
}
LEVEL_SD = {
    "lap_time_s": 12.0,
    "dtw": 5.0,
    "jerk": 0.8,
    "collisions": 0.0,
    "parking_time_s": 6.0,
    "success": 0.0,
}
TRIAL_SD = {"lap_time_s": 4.0, "dtw": 2.0, "jerk": 0.3, "parking_time_s": 3.0}
GAIN_SD = {
    "lap_time_s": 3.0,
    "dtw": 1.5,
    "jerk": 0.3,
    "collisions": 0.5,
    "parking_time_s": 1.5,
    "success": 0.1,
}
TRACK_LENGTH_M = 1200.0
T0 = dt.datetime(2026, 3, 2, 9, 0, tzinfo=dt.UTC)


@dataclass
class SynthSpec:
    """What to generate. `gains[c][m]` is the true mean learning gain of condition c on metric
    m (in-distribution), `gains_ood` the parking out-of-distribution one."""

    task: str = "racing"
    n_per_condition: int = 10
    gains: Mapping[str, Mapping[str, float]] | None = None
    gains_ood: Mapping[str, Mapping[str, float]] | None = None
    practice_collisions: Mapping[str, float] | None = None
    noise: float = 1.0  # 0: every participant has exactly the condition's gain
    samples_per_trial: int = 600
    hz: float = 60.0
    seed: int = 0
    exclude_one_participant: bool = True
    exclude_one_trial: bool = True
    protocol_path: Path | None = None
    name: str | None = None
    psn_decisions: bool = True  # PSN practice trials get beam-search rows (psn_decisions)

    def resolved(self) -> SynthSpec:
        if self.task not in GAINS:
            raise ValueError(f"task must be one of {sorted(GAINS)}, got {self.task!r}")
        return SynthSpec(
            **{
                **self.__dict__,
                "gains": self.gains or GAINS[self.task],
                "gains_ood": self.gains_ood or GAINS_OOD,
                "practice_collisions": self.practice_collisions or PRACTICE_COLLISIONS[self.task],
                "protocol_path": self.protocol_path
                or ROOT / "study_protocols" / f"{self.task}.yaml",
            }
        )


@dataclass
class SynthResult:
    study_id: int
    participants: int
    trials: int
    samples: int
    excluded_participants: list[int] = field(default_factory=list)
    excluded_trials: list[int] = field(default_factory=list)


def _metrics_for(task: str) -> tuple[str, ...]:
    return (
        ("lap_time_s", "dtw", "jerk", "collisions")
        if task == "racing"
        else ("parking_time_s", "collisions", "success")
    )


def write_study(engine: Engine, spec: SynthSpec | None = None) -> SynthResult:
    """Generate the study described by `spec` into `engine`'s (migrated) database."""
    spec = (spec or SynthSpec()).resolved()
    # resolved() fills these in
    assert spec.protocol_path is not None and spec.gains is not None and spec.gains_ood is not None
    protocol, yaml_text = load_protocol(spec.protocol_path)
    if protocol.task != spec.task:
        raise ValueError(f"protocol {spec.protocol_path} is for {protocol.task}, not {spec.task}")
    rng = np.random.default_rng(spec.seed)
    t = Base.metadata.tables
    conditions: list[str] = list(protocol.conditions)
    metrics = _metrics_for(spec.task)
    with engine.begin() as conn:
        study_key = conn.execute(
            insert(t["studies"]).values(
                name=spec.name or f"{protocol.name} (generated)",
                task=protocol.task,
                protocol_yaml=yaml_text,
                protocol=protocol.model_dump(mode="json"),
                protocol_hash=protocol_hash(yaml_text),
                status="closed",
                seed=spec.seed,
                created_at=T0,
            )
        ).inserted_primary_key
        assert study_key is not None  # a single-row insert
        study_id = study_key[0]
        pid0 = conn.execute(select(func.coalesce(func.max(t["participants"].c.id), 0))).scalar_one()
        tid0 = conn.execute(select(func.coalesce(func.max(t["trials"].c.id), 0))).scalar_one()
    plan = [(ph.name, k, ph.start) for ph in protocol.phases for k in range(ph.trials)]
    participants: list[dict[str, Any]] = []
    trials: list[dict[str, Any]] = []
    answers: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    result = SynthResult(study_id, 0, 0, 0)
    order = [c for _ in range(spec.n_per_condition) for c in conditions]
    for i, cond in enumerate(order):
        pid = pid0 + i + 1
        start = T0 + dt.timedelta(minutes=40 * i)
        level = {m: LEVEL[m] + rng.normal(0, LEVEL_SD[m] * spec.noise) for m in metrics}
        gain = {m: spec.gains[cond][m] + rng.normal(0, GAIN_SD[m] * spec.noise) for m in metrics}
        gain_ood = {
            m: spec.gains_ood[cond].get(m, 0.0) + rng.normal(0, GAIN_SD[m] * spec.noise)
            for m in metrics
        }
        excluded = spec.exclude_one_participant and i == len(order) - 1
        participants.append(
            dict(
                id=pid,
                study_id=study_id,
                code=f"synth-{study_id}-{pid}",
                condition=cond,
                assignment_index=i,
                status="completed",
                consent_at=start,
                current_step=len(plan) + 4,
                excluded=excluded,
                exclusion_reason="did not follow the instructions" if excluded else None,
                is_bot=True,
                completion_code=f"C{pid:05d}",
                last_seen_at=start,
                created_at=start,
                finished_at=start + dt.timedelta(minutes=35),
            )
        )
        by_phase: dict[str, list[int]] = {}
        for seq, (phase, _k, _variant) in enumerate(plan):
            by_phase.setdefault(phase, []).append(seq)
        for seq, (phase, k, variant) in enumerate(plan):
            tid = tid0 + len(trials) + 1
            assistance = cond if phase == "practice" else "none"
            values = _trial_metrics(
                spec, metrics, phase, k, len(by_phase[phase]), level, gain, gain_ood, cond, rng
            )
            trial_excluded = spec.exclude_one_trial and phase == "baseline" and k == 0 and i == 0
            if excluded or trial_excluded:  # absurd outliers: only right if they are dropped
                values = {
                    m: (v * 10 + 100 if isinstance(v, float) else v) for m, v in values.items()
                }
            began = start + dt.timedelta(minutes=3 * seq + 5)
            trials.append(
                dict(
                    id=tid,
                    participant_id=pid,
                    study_id=study_id,
                    task=spec.task,
                    phase=phase,
                    phase_index=k,
                    seq=seq,
                    attempt=1,
                    assistance=assistance,
                    start_variant=variant,
                    status="completed",
                    started_at=began,
                    ended_at=began + dt.timedelta(seconds=spec.samples_per_trial / spec.hz),
                    excluded=trial_excluded,
                    exclusion_reason="controller disconnected" if trial_excluded else None,
                    end_reason="finished",
                    metrics=values,
                )
            )
            if trial_excluded:
                result.excluded_trials.append(tid)
            events.append(
                dict(
                    at=began,
                    actor=f"participant:{pid}",
                    action="trial_started",
                    study_id=study_id,
                    participant_id=pid,
                    trial_id=tid,
                    payload={"phase": phase, "k": k},
                )
            )
        if excluded:
            result.excluded_participants.append(pid)
        for item in protocol.questionnaire:
            num = float(rng.integers(1, item.scale + 1)) if item.type == "likert" else None
            answers.append(
                dict(
                    participant_id=pid,
                    item_id=item.id,
                    value_num=num,
                    value_text=None if num is not None else f"answer of {pid}",
                    answered_at=start + dt.timedelta(minutes=34),
                )
            )
    with engine.begin() as conn:
        conn.execute(insert(t["participants"]), participants)
        conn.execute(insert(t["trials"]), trials)
        if answers:
            conn.execute(insert(t["questionnaire_responses"]), answers)
        conn.execute(insert(t["events"]), events)
    result.participants, result.trials = len(participants), len(trials)
    result.samples = _write_samples(engine, spec, trials, order, pid0, rng)
    if spec.psn_decisions:
        _write_decisions(engine, spec, trials)
    return result


DECISION_EVERY = 30  # ticks between racing beam searches (the policy's 0.5 s replan at 60 Hz)


def _write_decisions(engine: Engine, spec: SynthSpec, trials: list[dict]) -> int:
    """Beam searches for the PSN practice trials: racing every DECISION_EVERY ticks over 5
    candidates, parking once over 8; the chosen one maximises J = 0.5 phi + 0.5 R (Eq. 2).
    A generator of its own, so the samples and metrics stay as they were without it."""
    rng = np.random.default_rng([spec.seed, 2])
    beam = 5 if spec.task == "racing" else 8
    rows = []
    for tr in trials:
        if tr["assistance"] != "psn" or tr["phase"] != "practice":
            continue
        n = max(1, spec.samples_per_trial)
        ticks = range(0, n, DECISION_EVERY) if spec.task == "racing" else range(1)
        for tick in ticks:
            phi, reward = rng.uniform(0, 1, beam), rng.uniform(0, 1, beam)
            j = 0.5 * phi + 0.5 * reward
            rows.append(
                dict(
                    trial_id=tr["id"],
                    tick=tick,
                    t=tick / spec.hz,
                    chosen=int(np.argmax(j)),
                    alpha=float(0.8 * (1 - rng.uniform())),
                    phi_mean=phi.tolist(),
                    reward=reward.tolist(),
                    j=j.tolist(),
                    goals=None,
                    ids=list(range(beam)),
                )
            )
    if rows:
        with engine.begin() as conn:
            conn.execute(insert(Base.metadata.tables["psn_decisions"]), rows)
    return len(rows)


def _trial_metrics(
    spec: SynthSpec,
    metrics: Sequence[str],
    phase: str,
    k: int,
    n_phase: int,
    level: Mapping[str, float],
    gain: Mapping[str, float],
    gain_ood: Mapping[str, float],
    cond: str,
    rng: np.random.Generator,
) -> dict[str, object]:
    out: dict[str, object] = {}
    g = {"baseline": None, "evaluation": gain, "evaluation_ood": gain_ood}.get(phase)
    for m in metrics:
        if m == "collisions":
            if phase == "practice":
                assert spec.practice_collisions is not None  # resolved() fills it in
                mean = spec.practice_collisions[cond]
            else:
                mean = level[m] - (g[m] if g is not None else 0.0)
            mean = max(mean, 0.0)
            out[m] = int(rng.poisson(mean)) if spec.noise > 0 else int(round(mean))
        elif m == "success":
            p = level[m] + (g[m] if g is not None else 0.0)
            p = min(max(p, 0.0), 1.0)
            # noise=0: exactly round(p * n) of the phase's trials succeed (the first ones)
            out[m] = bool(rng.random() < p) if spec.noise > 0 else k < round(p * n_phase)
        else:
            base = level[m]
            if phase == "practice":
                value = base - 0.5 * gain[m]
            else:
                value = base - (g[m] if g is not None else 0.0)
            out[m] = float(value + rng.normal(0, TRIAL_SD[m] * spec.noise))
    if spec.task == "racing":
        out["task_completed"] = True
    else:
        out["task_completed"] = bool(out.get("success", True))
    return out


# -- samples -----------------------------------------------------------------------------------


def track_centreline(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, |curvature|) at arc fraction s in [0, 1) of the racing circuit: the simulation's
    track when present (analysis.world), else a synthetic oval with a tight hairpin."""
    track = racing_track()
    if track is not None:
        pos = s * track.n
        i0 = np.floor(pos).astype(int) % track.n
        i1, w = (i0 + 1) % track.n, pos - np.floor(pos)
        c = track.centerline
        x = c[i0, 0] * (1 - w) + c[i1, 0] * w
        y = c[i0, 1] * (1 - w) + c[i1, 1] * w
        return x, y, np.abs(track.curvature[i0])
    th = 2 * np.pi * s
    r = 150 + 40 * np.cos(2 * th) - 60 * np.exp(-((s - 0.8) ** 2) / 0.002)
    return r * np.cos(th) * 1.3, r * np.sin(th), np.exp(-((s - 0.8) ** 2) / 0.004) / 50


def _track_length() -> float:
    track = racing_track()
    return track.length if track is not None else TRACK_LENGTH_M


def _racing_trial(n: int, hz: float, rng: np.random.Generator, skill: float) -> dict:
    t = np.arange(n) / hz
    speed = 25 + 8 * skill + 3 * np.sin(t / 7 + rng.uniform(0, 6))
    s = (rng.uniform(0, 1) + np.cumsum(speed) / hz / _track_length()) % 1.0
    cx, cy, curv = track_centreline(s)
    dx, dy = np.gradient(cx), np.gradient(cy)
    norm = np.hypot(dx, dy) + 1e-9
    offset = (2.5 - skill) * np.sin(t / 3 + rng.uniform(0, 6)) + rng.normal(0, 0.05, n)
    x, y = cx - dy / norm * offset, cy + dx / norm * offset
    yaw = np.arctan2(dy, dx)
    tight = np.clip(curv / 0.03, 0, 1)  # learnable where the turns are tight (Sec. 5.1)
    phi = np.clip(0.1 + 0.75 * tight * (1 - 0.3 * (speed - 25) / 8) + 0.05 * offset / 3, 0, 1)
    return dict(t=t, x=x, y=y, yaw=yaw, speed=speed, phi=phi)


def _parking_trial(n: int, hz: float, rng: np.random.Generator, skill: float) -> dict:
    """Approach along the right lane to a stop point beside the gap (the end of the approach
    phase, which varies), then reverse into the spot. The layout is server/sim/parking.py's:
    approach from x = -45 m on the lane at y = 4.15 m, spot centre (0, 1.2) heading +x."""
    t = np.arange(n) / hz
    u = np.minimum(t / (t[-1] + 1e-9) * (1.2 + skill), 1.0)  # progress of the manoeuvre
    x0, y0 = -45.0 + rng.uniform(-1, 1), 4.15 + rng.uniform(-0.3, 0.3)
    xe, ye = rng.uniform(2, 12), rng.uniform(3.2, 4.8)  # approach end state
    a = np.clip(u / 0.55, 0, 1)
    b = np.clip((u - 0.55) / 0.45, 0, 1)
    sa = 0.5 - 0.5 * np.cos(np.pi * a)
    sb = 0.5 - 0.5 * np.cos(np.pi * b)
    spot_y = 1.2
    x = np.where(u < 0.55, x0 + (xe - x0) * sa, xe * (1 - sb))
    y = np.where(
        u < 0.55,
        y0 + (ye - y0) * sa,
        spot_y
        + (ye - spot_y) * (1 - sb) ** 2 * (3 - 2 * (1 - sb))
        + rng.normal(0, 0.15 * (1 - skill)) * np.sin(np.pi * sb),
    )
    yaw = np.arctan2(np.gradient(y), np.gradient(x) + 1e-9)
    yaw = np.where(u < 0.55, yaw, yaw + np.pi)  # reversing: the car faces +x
    speed = np.hypot(np.gradient(x), np.gradient(y)) * hz
    # highest learnability directly in front of the target spot (Sec. 5.2, Fig. 4)
    phi = np.clip(0.1 + 0.85 * np.exp(-((x - 5) ** 2 / 10 + (y - 3.6) ** 2 / 0.8)), 0, 1)
    return dict(t=t, x=x, y=y, yaw=yaw, speed=speed, phi=phi)


def trial_samples(
    trial_id: int,
    task: str,
    n: int,
    hz: float,
    assistance: str,
    rng: np.random.Generator,
    skill: float,
    psn_alpha: float = 0.8,
    collisions: int = 0,
) -> list[tuple]:
    """Rows in SAMPLE_COLUMNS order for one trial."""
    g = (_racing_trial if task == "racing" else _parking_trial)(n, hz, rng, skill)
    yaw, speed = g["yaw"], g["speed"]
    vx, vy = speed * np.cos(yaw), speed * np.sin(yaw)
    yaw_rate = np.gradient(np.unwrap(yaw)) * hz
    steer_raw = np.clip(yaw_rate / 2 + rng.normal(0, 0.1 * (1.5 - skill), n), -1, 1)
    throttle_raw = np.clip(0.6 + rng.normal(0, 0.15, n), 0, 1)
    brake_raw = np.clip(rng.normal(0, 0.1, n), 0, 1)
    phi = g["phi"]
    if assistance == "blended_matched":  # PSN's alpha' values, each held 0.5 s, not the state's
        every = max(int(round(0.5 * hz)), 1)
        alpha = np.repeat(rng.choice(psn_alpha * (1 - phi), -(-n // every)), every)[:n]
    else:
        alpha = {"none": np.zeros(n), "blended": np.full(n, 0.8), "psn": psn_alpha * (1 - phi)}[
            assistance
        ]  # Algorithm 1, line 13
    steer = (1 - alpha) * steer_raw + alpha * np.clip(yaw_rate / 2, -1, 1)
    collision = np.zeros(n, dtype=bool)
    if collisions:
        collision[rng.choice(n, size=min(collisions, n), replace=False)] = True
    zeros = np.zeros(n)
    cand = rng.integers(0, 5, n) if assistance == "psn" else None
    cols = dict(
        trial_id=[trial_id] * n,
        tick=range(n),
        t=g["t"],
        x=g["x"],
        y=g["y"],
        z=zeros,
        yaw=yaw,
        pitch=zeros,
        roll=zeros,
        vx=vx,
        vy=vy,
        vz=zeros,
        yaw_rate=yaw_rate,
        steer_raw=steer_raw,
        throttle_raw=throttle_raw,
        brake_raw=brake_raw,
        steer=steer,
        throttle=throttle_raw,
        brake=brake_raw,
        alpha=alpha,
        phi_zpd=phi,
        collision=collision,
        candidate=cand if cand is not None else [None] * n,
        goal_x=g["x"] + 5 if assistance == "psn" else [None] * n,
        goal_y=g["y"] if assistance == "psn" else [None] * n,
    )
    lists = [
        v.tolist() if isinstance(v, np.ndarray) else list(v)
        for v in (cols[c] for c in SAMPLE_COLUMNS)
    ]
    return list(zip(*lists, strict=True))


def _write_samples(
    engine: Engine,
    spec: SynthSpec,
    trials: list[dict],
    order: list[str],
    pid0: int,
    rng: np.random.Generator,
    batch: int = 200_000,
) -> int:
    if spec.samples_per_trial <= 0:
        return 0
    rows: list[tuple] = []
    written = 0
    for tr in trials:
        phase_skill = {"baseline": 0.0, "practice": 0.5}.get(tr["phase"], 1.0)
        skill = min(
            1.0, phase_skill * (1.0 if order[tr["participant_id"] - pid0 - 1] == "psn" else 0.7)
        )
        rows += trial_samples(
            tr["id"],
            spec.task,
            spec.samples_per_trial,
            spec.hz,
            tr["assistance"],
            rng,
            skill,
            collisions=int(tr["metrics"].get("collisions", 0) or 0),
        )
        if len(rows) >= batch:
            written += write_rows(engine, rows)
            rows = []
    written += write_rows(engine, rows)
    return written


def samples_per_trial_for(total: int, participants: int, trials_per_participant: int) -> int:
    """Ticks per trial so that the study has about `total` samples."""
    return max(1, math.ceil(total / (participants * trials_per_participant)))


def make_database(url: str, *specs: SynthSpec) -> list[SynthResult]:
    """Migrate the database at `url` (server.storage.db.upgrade) and write one generated study
    per spec into it."""
    from server.storage.db import make_engine, upgrade

    upgrade(url)
    engine = make_engine(url)
    try:
        return [write_study(engine, s) for s in (specs or (SynthSpec(),))]
    finally:
        engine.dispose()
