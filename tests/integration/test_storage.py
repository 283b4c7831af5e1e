"""Storage on real engines: migrations, the data model, the batched sample writer."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import func, inspect, select, text

from server.storage import db, repo
from server.storage.models import (
    SAMPLE_COLUMNS,
    Base,
    Event,
    Participant,
    Sample,
    schema_comparison_filter,
)
from server.storage.samples import SampleWriter, write_rows
from server.study.protocol import load_protocol
from tests.support.trials import study_with_trial


def _engine(url: str):
    return db.engine_for(url)


def test_migrations_round_trip(db_url: str) -> None:
    eng = _engine(db_url)
    assert "samples" in inspect(eng).get_table_names()
    db.downgrade(db_url, "base")
    assert set(inspect(eng).get_table_names()) <= {"alembic_version"}
    db.upgrade(db_url, "head")
    assert db.current_revision(db_url) is not None
    assert {"studies", "participants", "trials", "samples", "events"} <= set(
        inspect(eng).get_table_names()
    )


def test_models_match_migrations(db_url: str) -> None:
    """Alembic's autogenerate finds no difference between the models and the migrated schema."""
    with _engine(db_url).connect() as conn:
        ctx = MigrationContext.configure(
            conn,
            opts={
                "compare_type": True,
                "include_object": schema_comparison_filter(conn.dialect.name),
            },
        )
        diff = compare_metadata(ctx, Base.metadata)
    assert diff == []


def test_drift_is_detected(db_url: str) -> None:
    """The comparison above can fail: a column the migrations lack is reported."""
    from sqlalchemy import Column, Integer, MetaData, Table

    md = MetaData()
    for t in Base.metadata.tables.values():
        t.to_metadata(md)
    Table("samples", md, Column("extra", Integer), extend_existing=True)
    with _engine(db_url).connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), md)
    assert any(d[0] == "add_column" and d[3].name == "extra" for d in diff)


def _rows(trial_id: int, start: int, n: int) -> list[tuple]:
    out = []
    for k in range(start, start + n):
        vals = [trial_id, k] + [k / 60.0] + [float(k)] * 18 + [k % 50 == 0, k % 5, 1.0, 2.0]
        out.append(tuple(vals))
    assert len(out[0]) == len(SAMPLE_COLUMNS)
    return out


def test_sample_writer_batches_and_never_duplicates(db_url: str) -> None:
    trial_id = study_with_trial(db_url)
    eng = _engine(db_url)
    writer = SampleWriter(db_url, flush_interval=0.05)
    for row in _rows(trial_id, 0, 3000):
        writer.add(row)
    assert writer.flush()
    # a retried batch (the same ticks again) is ignored, not written twice
    write_rows(eng, _rows(trial_id, 2990, 20))
    writer.close()
    with db.session_scope(db_url) as s:
        n = s.scalar(select(func.count()).select_from(Sample).where(Sample.trial_id == trial_id))
        ticks = s.scalars(
            select(Sample.tick).where(Sample.trial_id == trial_id).order_by(Sample.tick)
        ).all()
        first = s.get(Sample, (trial_id, 50))
    assert n == 3010
    assert ticks == list(range(3010))
    assert first.collision is True and first.candidate == 0 and first.goal_y == 2.0


def test_written_samples_read_back_exactly_with_nulls_and_nan(db_url: str) -> None:
    """Every value survives the fast path (PostgreSQL: a binary COPY stream built with numpy):
    NULL in each nullable column in every combination, NaN, negative and extreme floats."""
    trial_id = study_with_trial(db_url)
    rows = []
    for k in range(64):
        phi = None if k & 1 else (float("nan") if k % 7 == 0 else k / 64)
        cand = None if k & 2 else k % 3
        gx = None if k & 4 else -1e300 * k
        gy = None if k & 8 else 5e-324 * (k % 2 + 1)
        rows.append(
            (
                trial_id,
                k,
                k / 60.0,
                *[(-1) ** j * (k + j / 7) for j in range(16)],
                0.25,
                phi,
                k % 3 == 0,
                cand,
                gx,
                gy,
            )
        )
    assert write_rows(_engine(db_url), rows) == 64
    with _engine(db_url).connect() as c:
        got = c.execute(
            text(
                f"select {', '.join(SAMPLE_COLUMNS)} from samples where trial_id = :t order by tick"
            ),
            {"t": trial_id},
        ).all()
    assert len(got) == 64
    for want, row in zip(rows, got, strict=True):
        for w, g in zip(want, row, strict=True):
            if isinstance(w, float) and w != w:  # NaN stays NaN (SQLite has none: NULL)
                assert g is None if db_url.startswith("sqlite") else g != g
            else:
                assert g == w and (w is None) == (g is None)


def test_samples_belong_to_a_trial_and_go_with_it(db_url: str) -> None:
    """The samples -> trials rule on both engines (PostgreSQL: checked per statement by
    migration 0002's triggers; SQLite: its foreign key): a batch for a trial that does not
    exist is refused whole, and deleting a trial deletes its samples."""
    keep, gone = study_with_trial(db_url), study_with_trial(db_url)
    eng = _engine(db_url)
    write_rows(eng, _rows(keep, 0, 50))
    write_rows(eng, _rows(gone, 0, 50))
    with pytest.raises(Exception, match="(?i)foreign key|does not exist"):
        write_rows(eng, _rows(keep, 50, 10) + _rows(987654, 0, 10))
    with eng.begin() as c:
        counts = dict(
            c.execute(
                text(
                    "select trial_id, count(*) from samples "
                    "where trial_id in (:a, :b) group by trial_id"
                ),
                {"a": keep, "b": gone},
            ).all()
        )
        assert counts == {keep: 50, gone: 50}  # the refused batch left nothing behind
        c.execute(text("delete from trials where id = :b"), {"b": gone})
    with eng.connect() as c:
        left = dict(
            c.execute(
                text(
                    "select trial_id, count(*) from samples "
                    "where trial_id in (:a, :b) group by trial_id"
                ),
                {"a": keep, "b": gone},
            ).all()
        )
    assert left == {keep: 50}


def test_sample_writer_holds_rows_while_database_is_away(tmp_path) -> None:
    """With the table unavailable the rows are held (never dropped) and written on recovery."""
    url = f"sqlite:///{tmp_path / 'away.sqlite'}"
    db.upgrade(url)
    trial_id = study_with_trial(url)
    eng = _engine(url)
    with eng.begin() as conn:
        conn.execute(text("ALTER TABLE samples RENAME TO samples_away"))
    writer = SampleWriter(url, flush_interval=0.02, max_held=100)
    for row in _rows(trial_id, 0, 150):
        writer.add(row)
    assert not writer.flush(timeout=0.2)
    assert writer.stats.held == 150 and writer.overflowed and writer.stats.failures >= 1
    with eng.begin() as conn:
        conn.execute(text("ALTER TABLE samples_away RENAME TO samples"))
    assert writer.flush(timeout=5)
    assert writer.stats.written == 150 and not writer.overflowed
    writer.close()


def test_participants_codes_and_events(db_url: str) -> None:
    model, text_ = load_protocol("study_protocols/racing.yaml")
    with db.session_scope(db_url) as s:
        study = repo.create_study(s, model, text_, seed=3)
        ps = repo.create_participants(s, study, 6)
        codes = [p.code for p in ps]
        sid = study.id
    assert len(set(codes)) == 6 and all(len(c) >= 32 for c in codes)
    with db.session_scope(db_url) as s:
        conds = sorted(
            p.condition for p in s.scalars(select(Participant).where(Participant.study_id == sid))
        )
        assert conds == sorted(["psn", "blended", "none"] * 2)
        assert repo.participant_by_code(s, codes[0]).id is not None
        assert repo.participant_by_code(s, "nope") is None
        actions = s.scalars(select(Event.action).where(Event.study_id == sid)).all()
    assert actions.count("participant.created") == 6 and "study.created" in actions


def test_zpd_artifacts_are_versioned_and_identified_by_content(db_url: str) -> None:
    def save(params: dict, **kw: object) -> object:
        return repo.save_zpd_artifact(
            s, "racing", "linear", params, {"trials": [1]}, sha256=str(params), features="f", **kw
        )

    with db.session_scope(db_url) as s:
        v1, v2 = save({"w": [1, 2]}), save({"w": [3]})
        again = save({"w": [1, 2]})  # the same content: the same artifact, no new version
        shipped = save({"w": [0]}, version=0)
        latest = repo.load_zpd_artifact(s, "racing")
        first = repo.load_zpd_artifact(s, "racing", 1)
        assert (v1.version, v2.version, again.id, shipped.version) == (1, 2, v1.id, 0)
        assert latest.params == {"w": [3]} and first.provenance["trials"] == [1]
        assert [a.version for a in repo.zpd_artifacts(s, "racing")] == [0, 1, 2]
        assert repo.zpd_artifact(s, str({"w": [3]})).version == 2


@pytest.mark.parametrize("bad", ["postgresql://u:p@127.0.0.1:1/none", "sqlite:////proc/x/y.db"])
def test_unreachable_database_is_one_clear_line(bad: str) -> None:
    with pytest.raises(db.DatabaseUnavailable) as info:
        db.check_connection(bad)
    msg = str(info.value)
    assert msg.startswith("cannot reach the database") and "\n" not in msg
    assert "p@" not in msg  # no password in logs
