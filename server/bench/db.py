"""`psnlab bench db`: the sample writer's throughput on SQLite and PostgreSQL, against the naive
way (ORM objects, one session add per row), and the tick jitter while the writer is busy."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from server.bench.report import emit
from server.storage import db
from server.storage.models import Participant, Sample, Study, Trial
from server.storage.sample_row import SampleRow
from server.storage.samples import SampleWriter, write_rows
from server.testing.tempserver import TempPostgres

N_FAST = 200_000  # rows per fast-path measurement
N_NAIVE = 10_000  # rows for the naive ORM path (it is slow)


def _rows(trial_id: int, n: int, start: int = 0) -> list[tuple]:
    rng = np.random.default_rng(0)
    vals = rng.standard_normal((n, 18)).tolist()
    return [
        (trial_id, start + k, k / 60.0, *v, k % 97 == 0, k % 5, 1.0, 2.0)
        for k, v in enumerate(vals)
    ]


def _trial(url: str) -> int:
    with db.session_scope(url) as s:
        st = Study(
            name="bench", task="racing", protocol_yaml="", protocol={}, protocol_hash="", seed=0
        )
        s.add(st)
        s.flush()
        p = Participant(
            study_id=st.id, code=f"bench-{time.time_ns()}", condition="none", assignment_index=0
        )
        s.add(p)
        s.flush()
        t = Trial(
            participant_id=p.id,
            study_id=st.id,
            task="racing",
            phase="baseline",
            phase_index=0,
            seq=0,
            assistance="none",
        )
        s.add(t)
        s.flush()
        return t.id


def fast_rows_per_s(url: str, n: int = N_FAST, batch: int = 10_000) -> float:
    """Rows/s through `write_rows` in batches as the SampleWriter writes them."""
    trial = _trial(url)
    rows = _rows(trial, n)
    eng = db.engine_for(url)
    write_rows(eng, _rows(_trial(url), 1000))  # warm the connection
    t0 = time.perf_counter()
    for i in range(0, n, batch):
        write_rows(eng, rows[i : i + batch])
    return n / (time.perf_counter() - t0)


def naive_rows_per_s(url: str, n: int = N_NAIVE) -> float:
    """ORM objects, one session.add per row, one commit per flush interval's worth (30 rows)."""
    trial = _trial(url)
    names = [c.name for c in Sample.__table__.columns]
    rows = _rows(trial, n)
    t0 = time.perf_counter()
    with db.session_scope(url) as s:
        for k, r in enumerate(rows):
            s.add(Sample(**dict(zip(names, r, strict=True))))
            if k % 30 == 29:
                s.commit()
    return n / (time.perf_counter() - t0)


def tick_jitter_ms(url: str, seconds: float = 3.0) -> dict[str, float]:
    """A 60 Hz loop adds one row per tick of 8 participants while the writer flushes; how late
    do the ticks start?"""
    writer = SampleWriter(url, flush_interval=0.5)
    trials = [_trial(url) for _ in range(8)]
    row = _rows(0, 1)[0]
    period = 1 / 60
    late: list[float] = []
    next_t = time.monotonic()
    tick = 0
    stop = time.monotonic() + seconds
    while time.monotonic() < stop:
        now = time.monotonic()
        if now < next_t:
            time.sleep(next_t - now)
        late.append((time.monotonic() - next_t) * 1000)
        for t in trials:
            writer.add(SampleRow(t, tick, *row[2:]))
        tick += 1
        next_t += period
    writer.close()
    a = np.array(late)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def main(json_out: bool = False) -> dict:
    rows: list[dict[str, object]] = []
    summary: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp, TempPostgres() as pg:
        sqlite_url = f"sqlite:///{Path(tmp) / 'bench.sqlite'}"
        pg_url = pg.create_database("bench")
        for url in (sqlite_url, pg_url):
            db.upgrade(url)
        for name, url in (("sqlite", sqlite_url), ("postgres", pg_url)):
            fast = fast_rows_per_s(url)
            naive = naive_rows_per_s(url)
            jit = tick_jitter_ms(url)
            rows.append(
                {
                    "engine": name,
                    "writer_rows_per_s": round(fast),
                    "naive_rows_per_s": round(naive),
                    "speedup": round(fast / naive, 1),
                    "tick_late_p50_ms": round(jit["p50"], 3),
                    "tick_late_p99_ms": round(jit["p99"], 3),
                    "tick_late_max_ms": round(jit["max"], 3),
                }
            )
            summary[f"{name}_rows_per_s"] = round(fast)
            summary[f"{name}_naive_rows_per_s"] = round(naive)
            summary[f"{name}_tick_late_p99_ms"] = round(jit["p99"], 3)
        summary["naive_rows_per_s"] = summary["sqlite_naive_rows_per_s"]
    return emit("db", rows, summary, json_out)
