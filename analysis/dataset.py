"""`analysis.load(source)`: a study as typed pandas DataFrames, from a database URL or from an
export folder written by `server/storage/export.py` (the same columns either way).

Frames (excluded rows are kept, flagged):

participants  one row per participant
    participant_id int64, study_id int64, code string, condition category (the protocol's
    order), assignment_index Int64, status string, consent_at / last_seen_at / created_at /
    finished_at datetime64[UTC], current_step Int64, excluded boolean (the experimenter's flag),
    exclusion_reason string, is_bot boolean, completion_code string.
trials        one row per trial (attempts included), the stored metrics expanded
    trial_id, participant_id, study_id int64; task string; phase category (baseline,
    practice, evaluation, evaluation_ood, calibration); phase_index Int64 (k within the phase,
    from 0); seq Int64 (position in the protocol); attempt Int64; assistance category (none,
    blended, blended_matched, psn); start_variant, status, end_reason, exclusion_reason
    string; started_at, ended_at datetime64[UTC]; excluded boolean; estimator_sha256 string
    and estimator_version Int64: the phi_zpd estimator the trial ran with
    (`data.study["estimator_artifacts"]` lists each with its provenance and quality report;
    `data.study["estimators"]` the study's frozen ones). Metrics (server/sim/metrics.py,
    computed at trial end): lap_time_s [s], dtw [m], jerk (mean |d^2u/dt^2| of the controls
    [1/s^2]), parking_time_s [s] float64; collisions Int64; success, task_completed boolean.
    status `completed` = the trial ran to its natural end (data complete): end_reason
    `finished` (the task ended by itself) or `time_limit`; task_completed = the laps were
    driven / the car parked. Exact meanings: server/storage/export.py
    TRIAL_CODEBOOK (also in an export's manifest.json). Added here: condition category (the
    participant's), participant_excluded boolean, and `included` boolean = status completed,
    neither the trial nor its participant excluded, and the last attempt at its protocol
    position. Client conditions (the participant's page, server/storage/export.py
    CLIENT_CODEBOOK): client_fps_median, client_fps_p5, client_latency_ms_median, ...
    (NA where the page sent none); trials meeting the protocol's `exclude_trials_if` are
    excluded (`client_excluded` true, the reason in exclusion_reason: analysis/client.py).
answers       one row per questionnaire answer
    response_id, participant_id int64, item_id string, value_num float64, value_text string,
    answered_at datetime64[UTC], plus condition and participant_excluded. A NASA-TLX item
    (`{id: tlx, type: nasa_tlx}`) is six rows, tlx_mental ... tlx_frustration (0-100); the
    participants frame then has those six and `tlx_raw_tlx`, their mean (the raw TLX score;
    NaN unless all six were answered): analysis/questionnaires.py.
    Sessions over days (a protocol with `sessions:`; every other protocol is one session):
    session Int64 (from 1), session_name string (the protocol's, "Session k" by default),
    delay_since_practice_h float64 (hours from the end of the participant's latest completed
    practice trial before this trial's start; NaN before any practice), evaluation_role
    string: for evaluation trials, `immediate` (in the last session with practice: the
    post-test right after training; every evaluation of a one-session protocol),
    `delayed` (a later session: a retention test) or `interim` (an earlier session); NA for
    other phases. Trial times are on the participant's study clock (server/study/clock.py).
sessions      one row per session a participant reached (server/storage/export.py
    SESSION_TYPES): participant_id, session, status (scheduled | started | completed |
    missed), opens_at, closes_at, started_at, ended_at, missed_at, delay_h (since the previous
    session's end), completion_code, reminders_sent; plus session_name, condition and
    participant_excluded. Empty for export folders older than the table.
events        the audit log of the study (event_id, at, actor, action, participant_id,
    trial_id, payload as JSON text).
decisions     PSN beam searches, one row per candidate (server/storage/export.py
    DECISION_CODEBOOK): trial_id, tick int64, t float64, candidate int64 (position in the
    beam), candidate_id Int64, chosen boolean, phi_mean, reward, j, alpha, goal_x, goal_y
    float64. Empty for studies without PSN, and for export folders older than the table.
samples       lazy: `data.samples` reads every sample (all columns, float64: ~200 bytes a row,
    so ~1.3 GB for 6.5 M samples). For big studies use `data.load_samples(columns=...,
    trial_ids=..., every=k)` (a subset, `every=k` keeps ticks divisible by k) or
    `data.iter_samples(chunk_rows=...)` (chunks in (trial_id, tick) order).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import Engine, text

from analysis import client, questionnaires
from server.storage import export as ex
from server.storage.models import ASSISTANCE, PHASES, SAMPLE_COLUMNS

# the paper's bar order: self-practice, BSA, PSN; the matched-assistance control beside BSA
CONDITION_ORDER = ("none", "blended", "blended_matched", "psn")
PHASE_ORDER = ("familiarisation", *PHASES, "calibration")


class _Samples:
    """Where the samples are; reads subsets or chunks on demand."""

    def iter(
        self,
        chunk_rows: int,
        columns: Sequence[str] | None,
        trial_ids: Iterable[int] | None,
        every: int,
    ) -> Iterator[pd.DataFrame]:
        raise NotImplementedError

    def count(self) -> int:
        raise NotImplementedError


class _DbSamples(_Samples):
    def __init__(self, engine: Engine, study_id: int) -> None:
        self.engine, self.study_id = engine, study_id

    def iter(self, chunk_rows, columns, trial_ids, every):
        with self.engine.connect() as conn:
            yield from ex.sample_chunks(
                conn,
                self.study_id,
                chunk_rows=chunk_rows,
                columns=columns,
                trial_ids=trial_ids,
                every=every,
            )

    def count(self) -> int:
        with self.engine.connect() as conn:
            return int(
                conn.execute(
                    text(
                        "SELECT COUNT(*) FROM samples WHERE trial_id IN "
                        "(SELECT id FROM trials WHERE study_id = :sid)"
                    ),
                    {"sid": self.study_id},
                ).scalar_one()
            )


class _FileSamples(_Samples):
    def __init__(self, folder: Path) -> None:
        self.parquet = folder / "samples.parquet"
        self.csv = folder / "samples.csv"
        if not self.parquet.exists() and not self.csv.exists():
            raise FileNotFoundError(f"{folder}: no samples.parquet or samples.csv")

    def iter(self, chunk_rows, columns, trial_ids, every):
        cols = (
            list(SAMPLE_COLUMNS)
            if columns is None
            else ["trial_id", "tick", *[c for c in columns if c not in ("trial_id", "tick")]]
        )
        unknown = set(cols) - set(SAMPLE_COLUMNS)
        if unknown:
            raise ValueError(f"unknown sample columns {sorted(unknown)}")
        ids = None if trial_ids is None else {int(i) for i in trial_ids}
        types = {c: ex.SAMPLE_TYPES[c] for c in cols}
        if self.parquet.exists():
            import pyarrow.parquet as pq

            f = pq.ParquetFile(self.parquet)
            raw = (b.to_pandas() for b in f.iter_batches(batch_size=chunk_rows, columns=cols))
        else:
            raw = pd.read_csv(self.csv, usecols=cols, chunksize=chunk_rows)
        for df in raw:
            if ids is not None:
                df = df[df["trial_id"].isin(ids)]
            if every > 1:
                df = df[df["tick"] % every == 0]
            if len(df):
                yield ex.coerce(df.reset_index(drop=True)[cols], types)

    def count(self) -> int:
        if self.parquet.exists():
            import pyarrow.parquet as pq

            return int(pq.ParquetFile(self.parquet).metadata.num_rows)
        return sum(len(c) for c in pd.read_csv(self.csv, usecols=["tick"], chunksize=500_000))


@dataclass
class StudyData:
    """A loaded study. See the module docstring for the columns."""

    study: dict[str, Any]
    participants: pd.DataFrame
    trials: pd.DataFrame
    answers: pd.DataFrame
    events: pd.DataFrame
    source: str
    _samples: _Samples = field(repr=False)
    decisions: pd.DataFrame = field(
        default_factory=lambda: ex.coerce(pd.DataFrame(), ex.DECISION_TYPES)
    )
    sessions: pd.DataFrame = field(
        default_factory=lambda: ex.coerce(pd.DataFrame(), ex.SESSION_TYPES)
    )

    @property
    def n_sessions(self) -> int:
        """The protocol's sessions (1 without a `sessions:` section)."""
        return len(session_names(self.study))

    @property
    def task(self) -> str:
        return str(self.study.get("task"))

    @property
    def conditions(self) -> list[str]:
        """Conditions present, in the paper's order (none, blended, blended_matched, psn)."""
        present = set(self.participants["condition"].dropna().astype(str))
        return [c for c in self.participants["condition"].cat.categories if c in present]

    def iter_samples(
        self,
        chunk_rows: int = 200_000,
        columns: Sequence[str] | None = None,
        trial_ids: Iterable[int] | None = None,
        every: int = 1,
    ) -> Iterator[pd.DataFrame]:
        """Samples in chunks of at most `chunk_rows` rows, in (trial_id, tick) order."""
        return self._samples.iter(chunk_rows, columns, trial_ids, every)

    def load_samples(
        self,
        columns: Sequence[str] | None = None,
        trial_ids: Iterable[int] | None = None,
        every: int = 1,
    ) -> pd.DataFrame:
        """A subset of the samples in memory (trial_id and tick are always included)."""
        chunks = list(self.iter_samples(500_000, columns, trial_ids, every))
        if not chunks:
            cols = (
                list(SAMPLE_COLUMNS)
                if columns is None
                else ["trial_id", "tick", *[c for c in columns if c not in ("trial_id", "tick")]]
            )
            return ex.coerce(pd.DataFrame(columns=cols), {c: ex.SAMPLE_TYPES[c] for c in cols})
        return pd.concat(chunks, ignore_index=True)

    def n_samples(self) -> int:
        return self._samples.count()

    @cached_property
    def samples(self) -> pd.DataFrame:
        """Every sample of the study (read on first use; can be large, see load_samples)."""
        return self.load_samples()

    def included_trials(self) -> pd.DataFrame:
        return self.trials[self.trials["included"]]

    def included_participants(self) -> pd.DataFrame:
        return self.participants[~self.participants["excluded"].fillna(False)]


def included_mask(trials: pd.DataFrame) -> pd.Series:
    """`included`: completed, neither the trial nor its participant excluded, and the last
    attempt at its protocol position."""
    last = trials.groupby(["participant_id", "seq"])["attempt"].transform("max")
    return (
        (trials["status"] == "completed").fillna(False)
        & ~trials["excluded"]
        & ~trials["participant_excluded"]
        & (trials["attempt"] == last).fillna(False)
    ).astype(bool)


def with_criteria(
    data: StudyData, source: client.ExcludeTrialsIf | dict[str, Any] | None
) -> StudyData:
    """`data` with these exclusion criteria on the client conditions (analysis/client.py) in
    place of the protocol's."""
    trials = client.flag(client.unflag(data.trials), client.criteria(source))
    trials["included"] = included_mask(trials)
    return dataclasses.replace(data, trials=trials)


def session_names(study: dict[str, Any]) -> list[str]:
    """The protocol's session names in order (one, "Session 1", without sessions)."""
    sessions = (study.get("protocol") or {}).get("sessions") or [{}]
    return [str(s.get("name") or f"Session {k}") for k, s in enumerate(sessions, 1)]


def practice_session(study: dict[str, Any]) -> int | None:
    """The last session with a practice phase (None: the protocol has no practice)."""
    phases = (study.get("protocol") or {}).get("phases") or []
    found = [int(p.get("session") or 1) for p in phases if p.get("name") == "practice"]
    return max(found) if found else None


def _session_columns(study: dict[str, Any], trials: pd.DataFrame) -> pd.DataFrame:
    """session (1 where unrecorded), session_name, evaluation_role, delay_since_practice_h."""
    trials = trials.copy()
    if "session" not in trials:
        trials["session"] = pd.Series(pd.NA, index=trials.index, dtype="Int64")
    trials["session"] = trials["session"].astype("Int64").fillna(1)
    names = session_names(study)
    trials["session_name"] = pd.Series(
        [
            names[int(k) - 1] if 0 < int(k) <= len(names) else f"Session {k}"
            for k in trials["session"]
        ],
        index=trials.index,
        dtype="string",
    )
    practice = practice_session(study)
    evaluation = trials["phase"].astype("string").str.startswith("evaluation").fillna(False)
    role = pd.Series(pd.NA, index=trials.index, dtype="string")
    if practice is None or len(names) < 2:
        role[evaluation] = "immediate"
    else:
        k = trials["session"].astype(int)
        role[evaluation & (k == practice)] = "immediate"
        role[evaluation & (k > practice)] = "delayed"
        role[evaluation & (k < practice)] = "interim"
    trials["evaluation_role"] = role
    trials["delay_since_practice_h"] = np.nan
    done = trials[(trials["phase"] == "practice") & (trials["status"] == "completed")]
    done = done.dropna(subset=["ended_at"])
    starts = trials.dropna(subset=["started_at"])
    if len(done) and len(starts):
        left = starts[["trial_id", "participant_id", "started_at"]].sort_values("started_at")
        right = done[["participant_id", "ended_at"]].sort_values("ended_at")
        m = pd.merge_asof(
            left,
            right,
            left_on="started_at",
            right_on="ended_at",
            by="participant_id",
            direction="backward",
        )
        delay = (m["started_at"] - m["ended_at"]).dt.total_seconds() / 3600.0
        trials["delay_since_practice_h"] = (
            trials["trial_id"].map(dict(zip(m["trial_id"], delay, strict=True))).astype("float64")
        )
    return trials


def _categorical(s: pd.Series, order: Sequence[str]) -> pd.Series:
    extra = sorted(set(s.dropna().astype(str)) - set(order))
    return pd.Categorical(
        s.astype("object").where(s.notna(), None), categories=[*order, *extra], ordered=True
    )


def _finish(
    study: dict[str, Any],
    participants: pd.DataFrame,
    trials: pd.DataFrame,
    answers: pd.DataFrame,
    events: pd.DataFrame,
    source: str,
    samples: _Samples,
    decisions: pd.DataFrame | None = None,
    sessions: pd.DataFrame | None = None,
) -> StudyData:
    proto_conditions = list((study.get("protocol") or {}).get("conditions") or [])
    order = [c for c in CONDITION_ORDER if c in proto_conditions or not proto_conditions]
    order += [c for c in proto_conditions if c not in order]
    participants = participants.copy()
    participants["condition"] = _categorical(participants["condition"], order)
    participants["excluded"] = participants["excluded"].fillna(False)
    info = participants.set_index("participant_id")[["condition", "excluded"]]
    trials = trials.copy()
    trials["phase"] = _categorical(trials["phase"], PHASE_ORDER)
    trials["assistance"] = _categorical(trials["assistance"], ASSISTANCE)
    trials["condition"] = _categorical(trials["participant_id"].map(info["condition"]), order)
    trials["participant_excluded"] = (
        trials["participant_id"].map(info["excluded"]).astype("boolean").fillna(False)
    )
    trials["excluded"] = trials["excluded"].fillna(False)
    # the protocol's exclusions by client conditions count as exclusions (analysis/client.py)
    trials = client.flag(
        trials, client.criteria((study.get("protocol") or {}).get("exclude_trials_if"))
    )
    trials["included"] = included_mask(trials)
    trials = _session_columns(study, trials)
    sessions = ex.coerce(pd.DataFrame() if sessions is None else sessions, ex.SESSION_TYPES)
    names = session_names(study)
    sessions["session_name"] = pd.Series(
        [names[k - 1] if 0 < k <= len(names) else f"Session {k}" for k in sessions["session"]],
        index=sessions.index,
        dtype="string",
    )
    sessions["condition"] = _categorical(sessions["participant_id"].map(info["condition"]), order)
    sessions["participant_excluded"] = (
        sessions["participant_id"].map(info["excluded"]).astype("boolean").fillna(False)
    )
    answers = answers.copy()
    answers["condition"] = _categorical(answers["participant_id"].map(info["condition"]), order)
    answers["participant_excluded"] = (
        answers["participant_id"].map(info["excluded"]).astype("boolean").fillna(False)
    )
    # NASA-TLX items: the subscales and the raw TLX score per participant
    participants = questionnaires.add_tlx(participants, answers, study.get("protocol"))
    if decisions is None:
        decisions = ex.coerce(pd.DataFrame(), ex.DECISION_TYPES)
    return StudyData(
        study,
        participants.reset_index(drop=True),
        trials.reset_index(drop=True),
        answers.reset_index(drop=True),
        events.reset_index(drop=True),
        source,
        samples,
        decisions.reset_index(drop=True),
        sessions.reset_index(drop=True),
    )


def _load_db(url: str | Engine, study_id: int | None) -> StudyData:
    if isinstance(url, Engine):
        engine = url
    else:
        from server.storage.db import engine_for

        engine = engine_for(url)
    with engine.connect() as conn:
        if study_id is None:
            ids = [r[0] for r in conn.execute(text("SELECT id FROM studies ORDER BY id"))]
            if len(ids) != 1:
                raise ValueError(f"the database holds {len(ids)} studies {ids}; pass study_id=")
            study_id = ids[0]
        study = ex.read_study(conn, study_id)
        participants = ex.participants_frame(conn, study_id)
        trials = ex.trials_frame(conn, study_id)
        answers = ex.answers_frame(conn, study_id)
        events = pd.concat(
            list(ex._events_chunks(conn, study_id, 100_000))
            or [ex.coerce(pd.DataFrame(), ex.EVENT_TYPES)],
            ignore_index=True,
        )
        decisions = pd.concat(list(ex.decision_chunks(conn, study_id)), ignore_index=True)
        sessions = ex.sessions_frame(conn, study_id)
    return _finish(
        study,
        participants,
        trials,
        answers,
        events,
        engine.url.render_as_string(hide_password=True),
        _DbSamples(engine, study_id),
        decisions,
        sessions,
    )


def _read_table(folder: Path, name: str, types: dict[str, str]) -> pd.DataFrame:
    pq, csv = folder / f"{name}.parquet", folder / f"{name}.csv"
    if pq.exists():
        df = pd.read_parquet(pq)
    elif csv.exists():
        df = pd.read_csv(csv, dtype=str, keep_default_na=False, na_values=[""])
    else:
        raise FileNotFoundError(f"{folder}: no {name}.parquet or {name}.csv")
    return ex.coerce(df, types)


def _load_folder(folder: Path) -> StudyData:
    manifest_path = folder / "manifest.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{folder}: not an export folder (no manifest.json)")
    manifest = json.loads(manifest_path.read_text())
    return _finish(
        manifest["study"],
        _read_table(folder, "participants", ex.PARTICIPANT_TYPES),
        _read_table(folder, "trials", ex.TRIAL_TYPES),
        _read_table(folder, "answers", ex.ANSWER_TYPES),
        _read_table(folder, "events", ex.EVENT_TYPES),
        str(folder),
        _FileSamples(folder),
        _read_decisions(folder),
        _read_optional(folder, "sessions", ex.SESSION_TYPES),
    )


def _read_optional(folder: Path, name: str, types: dict[str, str]) -> pd.DataFrame | None:
    """A table newer than the export folder: None (an empty frame), not an error."""
    if not any((folder / f"{name}.{ext}").exists() for ext in ("parquet", "csv")):
        return None
    return _read_table(folder, name, types)


def _read_decisions(folder: Path) -> pd.DataFrame | None:
    """An export made before the decisions table has none: an empty frame, not an error."""
    if not any((folder / f"decisions.{ext}").exists() for ext in ("parquet", "csv")):
        return None
    return _read_table(folder, "decisions", ex.DECISION_TYPES)


def load(source: str | Path | Engine, study_id: int | None = None) -> StudyData:
    """Load a study from a database URL / Engine (`study_id` needed when it holds several) or
    from an export folder."""
    if isinstance(source, Engine):
        return _load_db(source, study_id)
    s = str(source)
    if "://" in s:
        return _load_db(s, study_id)
    folder = Path(s)
    if not folder.is_dir():
        raise FileNotFoundError(f"{s}: neither a database URL (dialect://...) nor a folder")
    return _load_folder(folder)
