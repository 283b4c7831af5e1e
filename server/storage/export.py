"""The one export writer of a study: participants, trials with their metrics, samples,
questionnaire answers, events and PSN decisions, as CSV and/or Parquet.

Long format (one row per participant / trial / sample / answer / event / candidate of a PSN
beam search, see DECISION_CODEBOOK) plus one wide row per participant (`participants_wide`:
the participant, each protocol trial's metrics as `<phase><k>_<metric>` and each answer as
`q_<item_id>`). Samples, events and decisions are streamed in
chunks of `chunk_rows` rows, so the memory of an export does not grow with the study: a
10-million-sample study is written with the same peak memory as a small one.

The column names and types defined here are the ones `analysis.load` reads (from a database or
from an export folder), so an analysis of a folder and of the database agree.

Folder layout: `manifest.json` (study row, counts, formats, columns) and `<table>.csv` /
`<table>.parquet` for each of TABLES."""

from __future__ import annotations

import datetime as dt
import io
import json
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import Connection, Engine, bindparam, text

from server.storage.client_columns import (
    CLIENT_CODEBOOK,
    CLIENT_TYPES,
    SYSTEM_CHECK_TYPES,
    client_columns,
    system_check_columns,
)
from server.storage.models import SAMPLE_COLUMNS

TABLES = (
    "participants",
    "participants_wide",
    "trials",
    "samples",
    "answers",
    "events",
    "decisions",
    "sessions",
)
FORMATS = ("csv", "parquet")
EXPORT_VERSION = 1

# Stored per-trial metrics (server/sim/metrics.py computes them at trial end), with their types.
METRIC_TYPES: dict[str, str] = {
    "lap_time_s": "float64",
    "dtw": "float64",
    "jerk": "float64",
    "collisions": "Int64",
    "parking_time_s": "float64",
    "success": "boolean",
    # the task done: all laps driven (racing) / parked (parking); see TRIAL_CODEBOOK
    "task_completed": "boolean",
}

# What the trial outcome columns mean (also written into manifest.json as "codebook").
TRIAL_CODEBOOK: dict[str, str] = {
    "status": "completed: the trial ran to its natural end, so its data are complete (the task "
    "ended by itself, or the time limit was reached); interrupted: it was cut short "
    "(see end_reason) and is run again as the next attempt; running: not ended yet.",
    "end_reason": "why the trial ended. finished: the task ended by itself (racing: the "
    "protocol's laps driven; parking: parked, or the car left the street); "
    "time_limit: trial.time_limit_s of simulated time reached first (status "
    "completed); aborted (experimenter), withdrawn (the participant withdrew "
    "from the study during it), disconnected (participant away past the "
    "reconnect grace), storage (samples could not be written), error (server "
    "fault), worker_lost (the participant's simulation process died), "
    "worker_hung (it stopped answering and was ended), "
    "server_restart / server_lost / server_stopped (the server went down or "
    "stopped), host_lost (its app host died: another host interrupted it once "
    "the dead host's lease expired): all of these are status interrupted.",
    "host": "the app host that ran the trial (PSNLAB_HOST_NAME; docs/scaling.md).",
    "estimator_sha256": "the phi_zpd estimator the trial ran with (PSN's nudges and alpha'; "
    "the phi_zpd recorded in every mode): zpd_artifacts.sha256, listed with its provenance and "
    "quality report in manifest.json's study.estimator_artifacts. estimator_version: its "
    "version for the task (0: the one shipped with the code). Empty for trials recorded "
    "before estimators were recorded.",
    "task_completed": "the participant did the task: every lap of trial.laps driven (racing), "
    "or the car parked (parking). False for a trial that ran out of time, "
    "even though its status is completed. (Trials recorded before this "
    "column existed carry `completed` instead, which meant end_reason == "
    "finished and counted time-outs as finished.)",
    "success": "parking: parked within the spot's tolerances (= parking_time_s is not NA).",
    "session": "the protocol session (from 1) the trial belongs to; a protocol without "
    "sessions is one. started_at and ended_at are on the participant's study clock "
    "(server/study/clock.py), like the sessions table's times.",
}
# One row per session of each participant (server/study/sessions.py): the window of a later
# session, when it started and ended or that it was missed. Times UTC, on the study clock.
SESSION_TYPES: dict[str, str] = {
    "participant_id": "int64",
    "session": "int64",
    "status": "string",
    "opens_at": "datetime",
    "closes_at": "datetime",
    "started_at": "datetime",
    "ended_at": "datetime",
    "missed_at": "datetime",
    "delay_h": "float64",
    "completion_code": "string",
    "reminders_sent": "Int64",
}
SESSION_CODEBOOK: dict[str, str] = {
    "(table)": "one row per session a participant reached: session 1 from consent, each later "
    "one once the one before ended (a protocol without sessions has session 1 only).",
    "status": "scheduled: its window is set, not started (yet); started; completed: its last "
    "trial completed; missed: the window closed before it was started.",
    "opens_at, closes_at": "the later session's window: opens_after_h after the previous "
    "session ended, open for window_h (NA for session 1, which begins at consent).",
    "delay_h": "hours from the end of the previous session to this one's start (NA for "
    "session 1 and for sessions not started).",
    "reminders_sent": "reminder e-mails sent for it (the addresses are never exported).",
}

PARTICIPANT_TYPES: dict[str, str] = {
    "participant_id": "int64",
    "study_id": "int64",
    "code": "string",
    "condition": "string",
    "assignment_index": "Int64",
    "status": "string",
    "consent_at": "datetime",
    "current_step": "Int64",
    "excluded": "boolean",
    "exclusion_reason": "string",
    "is_bot": "boolean",
    "completion_code": "string",
    "last_seen_at": "datetime",
    "created_at": "datetime",
    "finished_at": "datetime",
    **SYSTEM_CHECK_TYPES,
    **{
        "withdrawn_at": "datetime",
        "panel": "string",
        "panel_pid": "string",
        "panel_params": "string",
    },  # recruitment panels (server/study/recruitment.py)
}
TRIAL_TYPES: dict[str, str] = {
    "trial_id": "int64",
    "participant_id": "int64",
    "study_id": "int64",
    "task": "string",
    "phase": "string",
    "phase_index": "Int64",
    "seq": "Int64",
    "attempt": "Int64",
    "assistance": "string",
    "start_variant": "string",
    "status": "string",
    "started_at": "datetime",
    "ended_at": "datetime",
    "excluded": "boolean",
    "exclusion_reason": "string",
    "end_reason": "string",
    "host": "string",
    "estimator_sha256": "string",
    "estimator_version": "Int64",
    "session": "Int64",
    **METRIC_TYPES,
    **CLIENT_TYPES,
}
ANSWER_TYPES: dict[str, str] = {
    "response_id": "int64",
    "participant_id": "int64",
    "item_id": "string",
    "value_num": "float64",
    "value_text": "string",
    "answered_at": "datetime",
}
EVENT_TYPES: dict[str, str] = {
    "event_id": "int64",
    "at": "datetime",
    "actor": "string",
    "action": "string",
    "study_id": "Int64",
    "participant_id": "Int64",
    "trial_id": "Int64",
    "payload": "string",
}
SAMPLE_TYPES: dict[str, str] = {
    c: (
        "int64"
        if c in ("trial_id", "tick")
        else "boolean"
        if c == "collision"
        else "Int16"
        if c == "candidate"
        else "float64"
    )
    for c in SAMPLE_COLUMNS
}
# PSN decisions, long: one row per candidate of each beam search (the psn_decisions table holds
# one row per search with JSON lists; tidy rows are what R and pandas group and count).
DECISION_TYPES: dict[str, str] = {
    "trial_id": "int64",
    "tick": "int64",
    "t": "float64",
    "candidate": "int64",
    "candidate_id": "Int64",
    "chosen": "boolean",
    "phi_mean": "float64",
    "reward": "float64",
    "j": "float64",
    "alpha": "float64",
    "goal_x": "float64",
    "goal_y": "float64",
}
DECISION_CODEBOOK: dict[str, str] = {
    "(table)": "one row per candidate of each PSN beam search (Eq. 2): racing searches at every "
    "replan (~0.5 s), parking once per trial; trials without PSN have no rows.",
    "tick": "the tick of the search: the samples row (trial_id, tick) it was made on; t is "
    "that row's simulated time in s.",
    "candidate": "position in the beam, from 0.",
    "candidate_id": "which candidate it is, comparable across searches (racing: the expert "
    "lap its route follows; parking: the approach cell); NA where the policy "
    "does not say. The samples' `candidate` column is the chosen position.",
    "chosen": "this candidate was chosen (argmax of J; ties go to the first).",
    "phi_mean": "(1/T) sum_i phi_zpd(s_i) over the candidate's states: Eq. 2's first term "
    "before w1.",
    "reward": "R(tau) as the policy scored it (server/assist/racing_psn.py, parking_psn.py), "
    "Eq. 2's second term before w2.",
    "j": "J(tau) = w1 * phi_mean + w2 * reward.",
    "alpha": "alpha' = alpha * (1 - phi_zpd(s)) at the search (the same on each row of it).",
    "goal_x, goal_y": "the candidate's goal in world m, where the task has one.",
}

_SQL_PARTICIPANTS = """
SELECT p.id AS participant_id, p.study_id, p.code, p.condition, p.assignment_index, p.status,
       p.consent_at, p.current_step, p.excluded, p.exclusion_reason, p.is_bot,
       p.completion_code, p.last_seen_at, p.created_at, p.finished_at, p.system_check,
       p.withdrawn_at, p.panel, p.panel_pid, p.panel_params
FROM participants p WHERE p.study_id = :sid ORDER BY p.id"""
_SQL_TRIALS = """
SELECT t.id AS trial_id, t.participant_id, t.study_id, t.task, t.phase, t.phase_index, t.seq,
       t.attempt, t.assistance, t.start_variant, t.status, t.started_at, t.ended_at,
       t.excluded, t.exclusion_reason, t.end_reason, t.host, t.estimator_sha256,
       t.estimator_version, t.session, t.metrics, t.client
FROM trials t WHERE t.study_id = :sid ORDER BY t.participant_id, t.seq, t.attempt, t.id"""
_SQL_ANSWERS = """
SELECT q.id AS response_id, q.participant_id, q.item_id, q.value_num, q.value_text, q.answered_at
FROM questionnaire_responses q JOIN participants p ON p.id = q.participant_id
WHERE p.study_id = :sid ORDER BY q.participant_id, q.id"""
_SQL_EVENTS = """
SELECT e.id AS event_id, e.at, e.actor, e.action, e.study_id, e.participant_id, e.trial_id,
       e.payload
FROM events e WHERE e.study_id = :sid ORDER BY e.id"""
_SQL_SESSIONS = """
SELECT s.participant_id, s.number AS session, s.status, s.opens_at, s.closes_at, s.started_at,
       s.ended_at, s.missed_at, s.completion_code, s.reminders_sent
FROM participant_sessions s WHERE s.study_id = :sid ORDER BY s.participant_id, s.number"""
_SAMPLE_SELECT = ", ".join(f"s.{c}" for c in SAMPLE_COLUMNS)


def _json(value: Any) -> Any:
    """JSON columns come back as dicts (PostgreSQL) or as text (SQLite); a NULL as None, or as
    NaN when pandas read it beside text (a running trial's metrics among ended ones)."""
    if value is None or isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict | list):
        return value
    return json.loads(value)


def coerce(df: pd.DataFrame, types: dict[str, str]) -> pd.DataFrame:
    """Give `df` the documented column types (missing columns are added, all NA); datetimes
    become timezone-aware UTC. Used for the database and for CSV / Parquet read back."""
    out = pd.DataFrame(index=df.index)
    for col, kind in types.items():
        s = df[col] if col in df.columns else pd.Series(pd.NA, index=df.index, dtype="object")
        if kind == "datetime":
            out[col] = (
                pd.to_datetime(s, utc=True, format="mixed")
                if len(s)
                else pd.Series(pd.NaT, index=df.index, dtype="datetime64[ns, UTC]")
            )
            if len(s) and out[col].isna().all():  # all empty (e.g. withdrawn_at): one unit
                out[col] = out[col].astype("datetime64[us, UTC]")  # from database, CSV, Parquet
        elif kind == "boolean":
            out[col] = _to_boolean(s)
        elif kind in ("Int64", "Int16"):
            out[col] = pd.to_numeric(s, errors="raise").astype(kind)
        elif kind == "int64":
            out[col] = pd.to_numeric(s, errors="raise").astype("int64")
        elif kind == "float64":
            out[col] = pd.to_numeric(s, errors="coerce").astype("float64")
        else:
            out[col] = s.astype("string")
    extra = [c for c in df.columns if c not in types]
    for col in extra:  # keep unknown columns (e.g. a metric a newer server stores) as they are
        out[col] = df[col]
    return out


def _to_boolean(s: pd.Series) -> pd.Series:
    if s.dtype == "boolean":
        return s
    mapping = {"true": True, "false": False, "1": True, "0": False, "1.0": True, "0.0": False}

    def one(v: Any) -> Any:
        if v is None or (isinstance(v, float) and np.isnan(v)) or v is pd.NA:
            return pd.NA
        if isinstance(v, str):
            key = v.strip().lower()
            if key == "":
                return pd.NA
            if key not in mapping:
                raise ValueError(f"not a boolean: {v!r}")
            return mapping[key]
        return bool(v)

    return pd.Series([one(v) for v in s], index=s.index, dtype="boolean")


# -- frames (the study's small tables, read whole) ---------------------------------------------


def read_study(conn: Connection, study_id: int) -> dict[str, Any]:
    row = (
        conn.execute(
            text(
                "SELECT id, name, task, protocol, protocol_hash, status, seed, "
                "created_at, estimators FROM studies WHERE id = :sid"
            ),
            {"sid": study_id},
        )
        .mappings()
        .first()
    )
    if row is None:
        raise LookupError(f"no study with id {study_id}")
    study = dict(row)
    study["protocol"] = _json(study["protocol"])
    study["created_at"] = str(study["created_at"]) if study["created_at"] is not None else None
    study["estimators"] = _json(study["estimators"])
    study["estimator_artifacts"] = estimator_artifacts(conn, study_id)
    return study


def estimator_artifacts(conn: Connection, study_id: int) -> list[dict[str, Any]]:
    """The phi_zpd artifacts the study froze or its trials ran with: identity, provenance and
    quality report (not their weights)."""
    rows = conn.execute(
        text(
            "SELECT a.task, a.version, a.sha256, a.kind, a.features, a.provenance, a.report, "
            "a.study_id, a.participant_id, a.created_at FROM zpd_artifacts a WHERE a.sha256 IN "
            "(SELECT t.estimator_sha256 FROM trials t WHERE t.study_id = :sid) "
            "OR a.study_id = :sid ORDER BY a.task, a.version"
        ),
        {"sid": study_id},
    ).mappings()
    frozen = (
        _json(
            conn.execute(
                text("SELECT estimators FROM studies WHERE id = :sid"), {"sid": study_id}
            ).scalar()
        )
        or {}
    )
    shas = {ref["sha256"] for ref in frozen.values()}
    out = [dict(r) for r in rows]
    if shas - {r["sha256"] for r in out}:
        more = conn.execute(
            text(
                "SELECT task, version, sha256, kind, features, provenance, report, study_id, "
                "participant_id, created_at FROM zpd_artifacts WHERE sha256 IN :shas"
            ).bindparams(bindparam("shas", expanding=True)),
            {"shas": sorted(shas - {r["sha256"] for r in out})},
        ).mappings()
        out += [dict(r) for r in more]
    for r in out:
        r["provenance"], r["report"] = _json(r["provenance"]), _json(r["report"])
        r["created_at"] = None if r["created_at"] is None else str(r["created_at"])
    return sorted(out, key=lambda r: (r["task"], r["version"]))


# Withheld from a pseudonymous export (an analyst's): the participant's link code (a bearer
# credential for their page) and the panel's identifiers (personal, and a way to their page
# through the open link). participant_id is the pseudonym that joins every table.
WITHHELD = ("code", "panel_pid", "panel_params")


def participants_frame(conn: Connection, study_id: int, pseudonymous: bool = False) -> pd.DataFrame:
    df = pd.read_sql(text(_SQL_PARTICIPANTS), conn, params={"sid": study_id})
    if pseudonymous:
        for col in WITHHELD:
            df[col] = None
    # the panel link's kept parameters, by name, as JSON text (one column whatever the panel)
    df["panel_params"] = [
        None if v is None else json.dumps(_json(v), sort_keys=True) for v in df["panel_params"]
    ]
    # a NULL JSON column may come back as NaN (pandas), not None
    checks = pd.DataFrame(
        [
            system_check_columns(_json(c) if isinstance(c, str | dict) else None)
            for c in df.pop("system_check")
        ],
        index=df.index,
    )
    return coerce(pd.concat([df, checks], axis=1), PARTICIPANT_TYPES)


def trials_frame(conn: Connection, study_id: int) -> pd.DataFrame:
    """One row per trial; the stored `metrics` JSON is expanded into typed columns."""
    df = pd.read_sql(text(_SQL_TRIALS), conn, params={"sid": study_id})
    metrics = pd.DataFrame([_json(m) or {} for m in df.pop("metrics")], index=df.index)
    metrics = metrics.reindex(columns=[*METRIC_TYPES, *sorted(set(metrics) - set(METRIC_TYPES))])
    client = pd.DataFrame(
        [client_columns(_json(c) if isinstance(c, str | dict) else None) for c in df.pop("client")],
        index=df.index,
    )
    return coerce(pd.concat([df, metrics, client], axis=1), TRIAL_TYPES)


def sessions_frame(conn: Connection, study_id: int) -> pd.DataFrame:
    """One row per participant session (SESSION_TYPES), with the delay since the previous
    session's end."""
    df = coerce(pd.read_sql(text(_SQL_SESSIONS), conn, params={"sid": study_id}), SESSION_TYPES)
    if len(df):
        prev_end = df.groupby("participant_id")["ended_at"].shift(1)
        same = df.groupby("participant_id")["session"].shift(1) == df["session"] - 1
        delay = (df["started_at"] - prev_end).dt.total_seconds() / 3600.0
        df["delay_h"] = delay.where(same.fillna(False)).astype("float64")
    return df


def answers_frame(conn: Connection, study_id: int) -> pd.DataFrame:
    return coerce(pd.read_sql(text(_SQL_ANSWERS), conn, params={"sid": study_id}), ANSWER_TYPES)


def _events_chunks(conn: Connection, study_id: int, chunk_rows: int) -> Iterator[pd.DataFrame]:
    result = conn.execution_options(stream_results=True, max_row_buffer=chunk_rows).execute(
        text(_SQL_EVENTS), {"sid": study_id}
    )
    cols = list(result.keys())
    for part in result.partitions(chunk_rows):
        df = pd.DataFrame.from_records(part, columns=cols)
        df["payload"] = [
            None if v is None else json.dumps(_json(v), sort_keys=True) for v in df["payload"]
        ]
        yield coerce(df, EVENT_TYPES)


_SQL_DECISIONS = """
SELECT d.trial_id, d.tick, d.t, d.chosen, d.alpha, d.phi_mean, d.reward, d.j, d.goals, d.ids
FROM psn_decisions d JOIN trials t ON t.id = d.trial_id
WHERE t.study_id = :sid ORDER BY d.trial_id, d.tick"""


def decision_chunks(
    conn: Connection, study_id: int, chunk_rows: int = 100_000
) -> Iterator[pd.DataFrame]:
    """The study's PSN decisions as DECISION_TYPES frames of about `chunk_rows` rows (one per
    candidate), in (trial_id, tick, candidate) order; one empty frame when there are none, so
    that a streamed CSV has its header."""
    result = conn.execution_options(stream_results=True, max_row_buffer=1000).execute(
        text(_SQL_DECISIONS), {"sid": study_id}
    )
    rows: list[dict[str, Any]] = []
    sent = False
    for d in result.mappings():
        phi, reward, j = _json(d["phi_mean"]), _json(d["reward"]), _json(d["j"])
        goals, ids = _json(d["goals"]) or [], _json(d["ids"]) or []
        for k in range(len(j)):
            g = goals[k] if k < len(goals) else None
            rows.append(
                {
                    "trial_id": d["trial_id"],
                    "tick": d["tick"],
                    "t": d["t"],
                    "candidate": k,
                    "candidate_id": ids[k] if k < len(ids) else None,
                    "chosen": k == d["chosen"],
                    "phi_mean": phi[k],
                    "reward": reward[k],
                    "j": j[k],
                    "alpha": d["alpha"],
                    "goal_x": g[0] if g else None,
                    "goal_y": g[1] if g else None,
                }
            )
        if len(rows) >= chunk_rows:
            yield coerce(pd.DataFrame(rows), DECISION_TYPES)
            rows, sent = [], True
    if rows or not sent:
        yield coerce(pd.DataFrame(rows, columns=list(DECISION_TYPES)), DECISION_TYPES)


def wide_frame(
    participants: pd.DataFrame, trials: pd.DataFrame, answers: pd.DataFrame
) -> pd.DataFrame:
    """One row per participant: its columns, then per protocol trial (phase, k) the metrics of
    its last attempt as `<phase><k+1>_<metric>`, then each answer as `q_<item_id>`."""
    wide = participants.set_index("participant_id")
    if len(trials):
        last = (
            trials.sort_values(["participant_id", "seq", "attempt"])
            .groupby(["participant_id", "seq"], as_index=False)
            .tail(1)
        )
        metric_cols = [c for c in last.columns if c not in TRIAL_TYPES or c in METRIC_TYPES]
        metric_cols = [c for c in metric_cols if last[c].notna().any()]
        slot = last["phase"].astype(str) + (last["phase_index"] + 1).astype(str)
        if "session" in last and (last["session"].fillna(1) > 1).any():  # phases recur by day
            slot = "s" + last["session"].fillna(1).astype(int).astype(str) + "_" + slot
        last = last.assign(slot=slot)
        order = last.drop_duplicates("slot").sort_values("seq")["slot"].tolist()
        piv = last.pivot(index="participant_id", columns="slot", values=metric_cols)
        piv = piv.swaplevel(axis=1).reindex(
            columns=pd.MultiIndex.from_product([order, metric_cols])
        )
        piv.columns = [f"{slot}_{m}" for slot, m in piv.columns]
        wide = wide.join(piv)
    if len(answers):
        val = (
            answers["value_num"]
            .astype("object")
            .where(answers["value_num"].notna(), answers["value_text"].astype("object"))
        )
        q = answers.assign(v=val).pivot(index="participant_id", columns="item_id", values="v")
        for c in q.columns:  # an item is numeric when all its answers are, else text
            num = pd.to_numeric(q[c], errors="coerce")
            q[c] = num if num.notna().sum() == q[c].notna().sum() else q[c].astype("string")
        q.columns = [f"q_{c}" for c in q.columns]
        wide = wide.join(q)
    return wide.reset_index()


# -- samples (the volume: streamed) ------------------------------------------------------------


FETCH_ROWS = 5_000  # driver rows held as Python objects at a time


def sample_chunks(
    conn: Connection,
    study_id: int,
    *,
    chunk_rows: int = 200_000,
    columns: Sequence[str] | None = None,
    trial_ids: Iterable[int] | None = None,
    every: int = 1,
) -> Iterator[pd.DataFrame]:
    """Samples of a study as typed DataFrames of at most `chunk_rows` rows, in (trial_id, tick)
    order. `columns` selects columns (trial_id and tick are always included), `trial_ids`
    selects trials and `every=k` keeps ticks divisible by k (a uniform subsample).

    Read through the driver's own cursor (a server-side cursor on PostgreSQL) in small
    batches that are turned into numpy columns at once: Python row objects cost ~40x the
    numbers they hold, so only FETCH_ROWS of them exist at any time."""
    cols = (
        list(SAMPLE_COLUMNS)
        if columns is None
        else ["trial_id", "tick", *[c for c in columns if c not in ("trial_id", "tick")]]
    )
    unknown = set(cols) - set(SAMPLE_COLUMNS)
    if unknown:
        raise ValueError(f"unknown sample columns {sorted(unknown)}; known: {SAMPLE_COLUMNS}")
    if every < 1:
        raise ValueError("every must be >= 1")
    if chunk_rows < 1:
        raise ValueError("chunk_rows must be >= 1")
    # Every value put into the SQL is an int, so the statement is safe to render literally.
    where = [f"s.trial_id IN (SELECT id FROM trials WHERE study_id = {int(study_id)})"]
    if trial_ids is not None:
        ids = sorted({int(i) for i in trial_ids})
        if not ids:
            return
        where.append(f"s.trial_id IN ({', '.join(map(str, ids))})")
    if every > 1:
        where.append(f"s.tick % {int(every)} = 0")
    sql = (
        f"SELECT {', '.join(f's.{c}' for c in cols)} FROM samples s "
        f"WHERE {' AND '.join(where)} ORDER BY s.trial_id, s.tick"
    )
    types = [SAMPLE_TYPES[c] for c in cols]
    parts: list[list[np.ndarray]] = []
    held = 0
    for rows in _driver_rows(conn, sql, min(FETCH_ROWS, chunk_rows)):
        parts.append(_columns(rows, types))
        held += len(rows)
        if held >= chunk_rows:
            yield _frame(parts, cols, types)
            parts, held = [], 0
    if parts:
        yield _frame(parts, cols, types)


def _driver_rows(conn: Connection, sql: str, batch: int) -> Iterator[list[tuple]]:
    dbapi = conn.connection.driver_connection
    assert dbapi is not None  # None only once the connection is closed
    if conn.dialect.name == "postgresql":  # a named cursor streams from the server
        cur = dbapi.cursor(name=f"psnlab_export_{id(conn)}")
    else:
        cur = dbapi.cursor()
    try:
        cur.execute(sql)
        while rows := cur.fetchmany(batch):
            yield rows
    finally:
        cur.close()


def _columns(rows: list[tuple], types: list[str]) -> list[np.ndarray]:
    arr = np.array(rows, dtype=object)
    out = []
    for j, kind in enumerate(types):
        col = arr[:, j]
        if kind == "int64":
            out.append(col.astype(np.int64))
        elif kind == "boolean":
            out.append(col.astype(bool))
        else:  # float64, Int16: None -> nan (Int16 gets its NA back in _frame)
            out.append(col.astype(np.float64))
    return out


def _frame(parts: list[list[np.ndarray]], cols: list[str], types: list[str]) -> pd.DataFrame:
    data: dict[str, Any] = {}
    for j, (c, kind) in enumerate(zip(cols, types, strict=True)):
        col = np.concatenate([p[j] for p in parts])
        if kind == "boolean":
            data[c] = pd.arrays.BooleanArray(col, np.zeros(len(col), dtype=bool))
        elif kind == "Int16":
            data[c] = pd.Series(col).astype(kind).array
        else:
            data[c] = col
    return pd.DataFrame(data, copy=False)


# -- writers -----------------------------------------------------------------------------------


def _arrow_schema(types: dict[str, str], df: pd.DataFrame):  # pyarrow.Schema
    import pyarrow as pa

    kinds = {
        "int64": pa.int64(),
        "Int64": pa.int64(),
        "Int16": pa.int16(),
        "float64": pa.float64(),
        "boolean": pa.bool_(),
        "string": pa.string(),
        "datetime": pa.timestamp("us", tz="UTC"),
    }
    fields = []
    for c in df.columns:
        kind = types.get(c)
        if kind is None:  # an extra metric: infer
            fields.append(pa.field(c, pa.array(df[c].astype("object"), from_pandas=True).type))
        else:
            fields.append(pa.field(c, kinds[kind]))
    return pa.schema(fields)


class _TableWriter:
    """Appends chunks of one table to CSV and/or Parquet files (both written by pyarrow from
    the same Arrow table, so the two formats hold the same values)."""

    def __init__(
        self, out_dir: Path, name: str, formats: Sequence[str], types: dict[str, str]
    ) -> None:
        self.out_dir, self.name, self.formats, self.types = out_dir, name, formats, types
        self.rows = 0
        self._writers: list[Any] = []
        self._schema = None
        self.paths: list[Path] = []

    def _open(self, df: pd.DataFrame) -> None:
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        self._schema = _arrow_schema(self.types, df)
        if "csv" in self.formats:
            path = self.out_dir / f"{self.name}.csv"
            opts = pacsv.WriteOptions(quoting_style="needed")
            self._writers.append(pacsv.CSVWriter(path, self._schema, write_options=opts))
            self.paths.append(path)
        if "parquet" in self.formats:
            path = self.out_dir / f"{self.name}.parquet"
            self._writers.append(pq.ParquetWriter(path, self._schema, compression="zstd"))
            self.paths.append(path)

    def write(self, df: pd.DataFrame) -> None:
        import pyarrow as pa

        if self._schema is None:
            self._open(df)
        table = pa.Table.from_pandas(df, schema=self._schema, preserve_index=False)
        for w in self._writers:
            w.write_table(table)
        self.rows += len(df)

    def close(self, empty: pd.DataFrame) -> None:
        if self._schema is None:
            self._open(empty)  # header-only files, so that a reader finds every table
        for w in self._writers:
            w.close()


@dataclass
class ExportSummary:
    out_dir: Path
    counts: dict[str, int] = field(default_factory=dict)
    paths: list[Path] = field(default_factory=list)


def _engine(source: str | Engine) -> Engine:
    if isinstance(source, Engine):
        return source
    from server.storage.db import engine_for

    return engine_for(source)


def export_study(
    source: str | Engine,
    study_id: int,
    out_dir: str | Path,
    *,
    formats: Sequence[str] = FORMATS,
    chunk_rows: int = 100_000,
    tables: Sequence[str] = TABLES,
    pseudonymous: bool = False,
) -> ExportSummary:
    """Write the study's tables into `out_dir` (created) and a `manifest.json`;
    `pseudonymous`: without the columns of WITHHELD (empty), as read-only roles get it."""
    bad = set(formats) - set(FORMATS)
    if bad or not formats:
        raise ValueError(f"formats must be among {FORMATS}, got {list(formats)}")
    bad = set(tables) - set(TABLES)
    if bad:
        raise ValueError(f"unknown tables {sorted(bad)}; known: {TABLES}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = ExportSummary(out)
    engine = _engine(source)
    with engine.connect() as conn:
        study = read_study(conn, study_id)
        participants = participants_frame(conn, study_id, pseudonymous)
        trials = trials_frame(conn, study_id)
        answers = answers_frame(conn, study_id)
        small = {
            "participants": (participants, PARTICIPANT_TYPES),
            "trials": (trials, TRIAL_TYPES),
            "answers": (answers, ANSWER_TYPES),
            "sessions": (sessions_frame(conn, study_id), SESSION_TYPES),
        }
        if "participants_wide" in tables:
            small["participants_wide"] = (
                wide_frame(participants, trials, answers),
                PARTICIPANT_TYPES,
            )
        for name, (df, types) in small.items():
            if name in tables:
                w = _TableWriter(out, name, formats, types)
                w.write(df)
                w.close(df)
                summary.counts[name], summary.paths = w.rows, summary.paths + w.paths
        streamed = {
            "samples": (lambda: sample_chunks(conn, study_id, chunk_rows=chunk_rows), SAMPLE_TYPES),
            "events": (lambda: _events_chunks(conn, study_id, chunk_rows), EVENT_TYPES),
            "decisions": (lambda: decision_chunks(conn, study_id, chunk_rows), DECISION_TYPES),
        }
        for name, (chunks, types) in streamed.items():
            if name not in tables:
                continue
            w = _TableWriter(out, name, formats, types)
            for chunk in chunks():
                w.write(chunk)
            w.close(coerce(pd.DataFrame(columns=list(types)), types))
            summary.counts[name], summary.paths = w.rows, summary.paths + w.paths
    manifest = {
        "export_version": EXPORT_VERSION,
        "exported_at": dt.datetime.now(dt.UTC).isoformat(),
        "study": study,
        "formats": list(formats),
        "pseudonymous": pseudonymous,  # True: WITHHELD columns are empty
        "counts": summary.counts,
        "metrics": list(METRIC_TYPES),
        "codebook": {
            "trials": TRIAL_CODEBOOK,
            "decisions": DECISION_CODEBOOK,
            "client_conditions": CLIENT_CODEBOOK,
            "sessions": SESSION_CODEBOOK,
        },
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, default=str))
    return summary


def stream_csv(
    source: str | Engine,
    study_id: int,
    table: str,
    chunk_rows: int = 50_000,
    pseudonymous: bool = False,
) -> Iterator[bytes]:
    """One table of a study as CSV bytes (the same bytes as export_study's file), chunk by
    chunk, for an HTTP streaming response (`pseudonymous`: as export_study's)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; known: {TABLES}")
    engine = _engine(source)
    with engine.connect() as conn:
        read_study(conn, study_id)  # a clear LookupError for a missing study
        types = {
            "samples": SAMPLE_TYPES,
            "events": EVENT_TYPES,
            "trials": TRIAL_TYPES,
            "answers": ANSWER_TYPES,
            "decisions": DECISION_TYPES,
            "sessions": SESSION_TYPES,
        }.get(table, PARTICIPANT_TYPES)
        if table == "samples":
            chunks: Iterable[pd.DataFrame] = sample_chunks(conn, study_id, chunk_rows=chunk_rows)
        elif table == "events":
            chunks = _events_chunks(conn, study_id, chunk_rows)
        elif table == "decisions":
            chunks = decision_chunks(conn, study_id, chunk_rows)
        elif table == "sessions":
            chunks = [sessions_frame(conn, study_id)]
        else:
            p = participants_frame(conn, study_id, pseudonymous)
            t = trials_frame(conn, study_id)
            a = answers_frame(conn, study_id)
            chunks = [
                {"participants": p, "trials": t, "answers": a}.get(table)
                if table != "participants_wide"
                else wide_frame(p, t, a)
            ]
        schema = None
        for df in chunks:
            first = schema is None
            schema = schema or _arrow_schema(types, df)
            buf = io.BytesIO()
            pacsv.write_csv(
                pa.Table.from_pandas(df, schema=schema, preserve_index=False),
                buf,
                pacsv.WriteOptions(include_header=first, quoting_style="needed"),
            )
            yield buf.getvalue()
