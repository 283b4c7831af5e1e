"""analysis.load from a database (SQLite and PostgreSQL) and from export folders."""

from __future__ import annotations

import pandas as pd
import pytest
from sqlalchemy import text

import analysis
from analysis.synth import SynthSpec, write_study
from server.storage import db
from server.storage.export import export_study


@pytest.fixture
def study(db_url: str) -> tuple[str, int]:
    engine = db.make_engine(db_url)
    made = write_study(
        engine, SynthSpec(task="parking", n_per_condition=2, samples_per_trial=50, seed=2)
    )
    engine.dispose()
    return db_url, made.study_id


def test_frames_are_typed_and_flag_exclusions(study) -> None:
    url, sid = study
    data = analysis.load(url, study_id=sid)
    p, t = data.participants, data.trials
    assert len(p) == 6 and len(t) == 6 * 10
    assert list(p["condition"].cat.categories[:3]) == ["none", "blended", "psn"]
    assert data.conditions == ["none", "blended", "psn"]
    assert str(t["started_at"].dtype).startswith("datetime64") and t["started_at"].dt.tz
    assert t["collisions"].dtype == "Int64" and t["success"].dtype == "boolean"
    assert t["parking_time_s"].dtype == "float64" and t["lap_time_s"].isna().all()
    assert t["phase"].dtype == "category" and "evaluation_ood" in set(t["phase"])
    # excluded rows are kept and flagged; `included` leaves them out
    assert p["excluded"].sum() == 1
    bad = p.loc[p["excluded"], "participant_id"].iloc[0]
    assert not t.loc[t["participant_id"] == bad, "included"].any()
    assert t.loc[t["participant_id"] == bad, "participant_excluded"].all()
    assert t["excluded"].sum() == 1 and t["included"].sum() == 60 - 10 - 1
    assert len(data.answers) == 6 * 2 and data.answers["value_num"].notna().sum() == 6
    assert (data.events["action"] == "trial_started").sum() == 60


def test_samples_are_lazy_subsets(study) -> None:
    url, sid = study
    data = analysis.load(url, study_id=sid)
    assert data.n_samples() == 60 * 50
    tid = int(data.trials["trial_id"].iloc[3])
    sub = data.load_samples(columns=["x", "phi_zpd"], trial_ids=[tid], every=10)
    assert list(sub.columns) == ["trial_id", "tick", "x", "phi_zpd"]
    assert sub["tick"].tolist() == [0, 10, 20, 30, 40] and (sub["trial_id"] == tid).all()
    chunks = list(data.iter_samples(chunk_rows=700))
    assert all(len(c) <= 700 for c in chunks) and sum(map(len, chunks)) == 3000
    full = data.samples
    assert full["collision"].dtype == "boolean" and full["candidate"].dtype == "Int16"
    # ordered by (trial_id, tick), with the collision onsets the stored metrics count
    assert full[["trial_id", "tick"]].equals(
        full[["trial_id", "tick"]].sort_values(["trial_id", "tick"], ignore_index=True)
    )
    with pytest.raises(ValueError, match="unknown sample columns"):
        data.load_samples(columns=["nope"])


@pytest.mark.parametrize("formats", [("parquet",), ("csv",)])
def test_export_folder_loads_the_same(study, tmp_path, formats) -> None:
    url, sid = study
    summary = export_study(url, sid, tmp_path / "exp", formats=formats, chunk_rows=1000)
    assert summary.counts["samples"] == 3000
    a, b = analysis.load(tmp_path / "exp"), analysis.load(url, study_id=sid)
    for name in ("participants", "trials", "answers", "events"):
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), obj=name)
    pd.testing.assert_frame_equal(a.samples, b.samples)
    assert a.study["id"] == sid and a.task == "parking"
    pd.testing.assert_frame_equal(
        a.load_samples(trial_ids=[int(b.trials.trial_id[5])], every=7),
        b.load_samples(trial_ids=[int(b.trials.trial_id[5])], every=7),
    )


def test_bad_sources_are_clear_errors(study, tmp_path) -> None:
    url, sid = study
    with pytest.raises(FileNotFoundError, match="neither a database URL"):
        analysis.load(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        analysis.load(tmp_path)
    with pytest.raises(LookupError, match="no study with id 999"):
        analysis.load(url, study_id=999)
    engine = db.make_engine(url)
    write_study(engine, SynthSpec(task="racing", n_per_condition=1, samples_per_trial=0))
    with engine.connect() as conn:
        assert conn.execute(text("SELECT COUNT(*) FROM studies")).scalar() == 2
    engine.dispose()
    with pytest.raises(ValueError, match="pass study_id"):
        analysis.load(url)
