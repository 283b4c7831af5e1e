"""Trial and participant ids are never given twice: deleting the newest participant does not
hand their ids to the next one (SQLite AUTOINCREMENT, migration 0009; PostgreSQL sequences),
and the migration that rebuilds SQLite's tables keeps every row of a study, samples included."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import func, select, text

from server.storage import db, repo
from server.storage.models import SAMPLE_COLUMNS, Participant, Sample, Trial
from server.storage.samples import write_rows
from server.study.protocol import load_protocol
from server.study.scrub import scrub
from tests.support.trials import study_with_trial


def _samples(url: str, trial_id: int, n: int) -> None:
    rows = [(trial_id, k, k / 60.0, *([float(k)] * 18), False, None, None, None) for k in range(n)]
    assert len(rows[0]) == len(SAMPLE_COLUMNS)
    assert write_rows(db.engine_for(url), rows) == n


def _new_trial(url: str) -> tuple[int, int]:
    """A new participant with one trial in a new study: (participant id, trial id)."""
    tid = study_with_trial(url)
    with db.session_scope(url) as s:
        return s.get_one(Trial, tid).participant_id, tid


def test_the_newest_participants_ids_are_not_given_again(db_url: str) -> None:
    pid, tid = _new_trial(db_url)
    with db.session_scope(db_url) as s:
        scrub(s, pid, keep_row=False)
    with db.session_scope(db_url) as s:
        assert s.get(Participant, pid) is None and s.get(Trial, tid) is None
    pid2, tid2 = _new_trial(db_url)
    assert pid2 > pid and tid2 > tid


def test_the_sqlite_rebuild_keeps_every_row(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'old.sqlite'}"
    db.upgrade(url, "0008")  # a database made before ids were kept
    tid = study_with_trial(url)
    _samples(url, tid, 120)
    model, text_ = load_protocol("study_protocols/parking.yaml")
    with db.session_scope(url) as s:
        other = repo.create_study(s, model, text_, seed=3)
        repo.create_participants(s, other, 4)
    with db.engine_for(url).connect() as c:
        before = {
            t: c.execute(text(f"SELECT count(*), max(rowid) FROM {t}")).one()
            for t in ("studies", "participants", "trials", "samples", "events")
        }
    db.upgrade(url)
    with db.engine_for(url).connect() as c:
        after = {t: c.execute(text(f"SELECT count(*), max(rowid) FROM {t}")).one() for t in before}
        assert after == before
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1  # back on for the app
        assert c.exec_driver_sql("PRAGMA foreign_key_check").all() == []
        ddl = c.execute(text("SELECT sql FROM sqlite_master WHERE name = 'trials'")).scalar()
        assert "AUTOINCREMENT" in ddl
    # The cascade still holds after the rebuild: a deleted trial takes its samples.
    with db.session_scope(url) as s:
        s.delete(s.get_one(Trial, tid))
    with db.session_scope(url) as s:
        assert s.scalar(select(func.count()).select_from(Sample)) == 0
