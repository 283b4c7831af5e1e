"""One `samples` row as the runner makes it (server/study/runner.py) and the sample writer
writes it (server/storage/samples.py), with no database library imported: a participant's worker
writes its samples without SQLAlchemy, which would otherwise sit in every worker's resident
memory (docs/performance.md, "Worker memory"). The table itself is `models.Sample`; models.py
checks at import that the two agree (the same columns, in order, and the same COPY types)."""

from __future__ import annotations

from typing import NamedTuple


class SampleRow(NamedTuple):
    """Its fields are the table's columns, in order. A NamedTuple is a tuple (built as cheaply,
    written by executemany and COPY as it is) whose positions have names, so the runner names
    each value."""

    trial_id: int
    tick: int
    t: float
    x: float
    y: float
    z: float
    yaw: float
    pitch: float
    roll: float
    vx: float
    vy: float
    vz: float
    yaw_rate: float
    steer_raw: float
    throttle_raw: float
    brake_raw: float
    steer: float
    throttle: float
    brake: float
    alpha: float
    phi_zpd: float | None
    collision: bool
    candidate: int | None
    goal_x: float | None
    goal_y: float | None


SAMPLE_COLUMNS: tuple[str, ...] = SampleRow._fields

# PostgreSQL's binary COPY types of the columns, in order (float8 unless named here)
_NOT_FLOAT = {"trial_id": "integer", "tick": "integer", "collision": "bool", "candidate": "int2"}
PG_COPY_TYPES: tuple[str, ...] = tuple(_NOT_FLOAT.get(c, "float8") for c in SAMPLE_COLUMNS)
