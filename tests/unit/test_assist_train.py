"""Training phi_zpd on recorded trials round-trips through a real (SQLite) database, by the
storage layer's public functions only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.assist import train, zpd
from server.storage import db, repo
from server.storage.models import SAMPLE_COLUMNS, Trial
from server.storage.samples import write_rows
from server.study.protocol import load_protocol

ROOT = Path(__file__).resolve().parents[2]


def _sample_rows(trial_id: int, assisted: bool, n: int = 900) -> list[tuple]:
    """A car driving along +x at 20 m/s; without help it crashes for x in [150, 250]."""
    rows = []
    for k in range(n):
        x = 20.0 * k / 60.0
        crash = (not assisted) and 150 <= x <= 250 and k % 30 == 0
        vals = dict.fromkeys(SAMPLE_COLUMNS, 0.0)
        vals.update(
            trial_id=trial_id,
            tick=k,
            t=k / 60.0,
            x=x,
            y=0.0,
            vx=20.0,
            alpha=0.8 if assisted else 0.0,
            phi_zpd=None,
            collision=crash,
            candidate=None,
            goal_x=None,
            goal_y=None,
        )
        rows.append(tuple(vals[c] for c in SAMPLE_COLUMNS))
    return rows


@pytest.fixture
def calibration_study(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> int:
    from server.config import get_settings

    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    model, text = load_protocol(ROOT / "study_protocols" / "zpd_calibration.yaml")
    with db.session_scope(sqlite_url) as s:
        study = repo.create_study(s, model, text, seed=1)
        p = repo.create_participants(s, study, 1)[0]
        ids = []
        for k, mode in enumerate(["blended", "none", "blended", "none"]):
            t = Trial(
                participant_id=p.id,
                study_id=study.id,
                task="racing",
                phase="calibration",
                phase_index=k,
                seq=k,
                assistance=mode,
                status="completed",
                metrics={"collisions": 0 if mode == "blended" else 4},
            )
            s.add(t)
            s.flush()
            ids.append((t.id, mode))
        sid = study.id
    eng = db.engine_for(sqlite_url)
    for tid, mode in ids:
        write_rows(eng, _sample_rows(tid, mode == "blended"))
    yield sid
    get_settings.cache_clear()


def test_training_round_trips_through_the_database(calibration_study: int, sqlite_url: str) -> None:
    v1 = train.train_from_study(calibration_study, "racing")
    v2 = train.train_from_study(calibration_study, "racing")
    assert (v1, v2) == (1, 2)  # versioned per task
    with db.session_scope(sqlite_url) as s:
        art = repo.load_zpd_artifact(s, "racing", version=1)
        assert art is not None and art.kind == "linear"
        assert len(art.provenance["trials"]) == 4
        assert art.provenance["study_id"] == calibration_study
        assert art.provenance["code_version"]
        est = zpd.from_dict(art.params)
    s = np.zeros((3, 7))
    s[:, 0] = [60.0, 140.0, 280.0]  # long before, just before, long after the crash zone
    s[:, 3] = 20.0
    phi = est(s)
    assert np.all((phi >= 0) & (phi <= 1))
    # assistance pays off just before the crash zone, not where both conditions drive alike
    assert phi[1] > phi[0] + 0.3 and phi[1] > phi[2] + 0.3


def test_training_needs_both_conditions(sqlite_url: str) -> None:
    import pandas as pd

    trials = pd.DataFrame({"trial_id": [1], "assistance": ["none"], "metrics": [{}]})
    with pytest.raises(ValueError, match="assisted and unassisted"):
        train.train_from_frames("racing", trials, pd.DataFrame())
    with pytest.raises(ValueError):
        train.train_from_study(1, "chess")


def test_export_writes_the_shipped_default(
    calibration_study: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`zpd train --export-default`: the estimator becomes the task's default, read back by
    `zpd.load_default` with the study named as its source."""
    monkeypatch.setattr(zpd, "DATA_DIR", tmp_path)
    version = train.train_from_study(calibration_study, "racing", export_default=True)
    shipped = zpd.load_default("racing")
    with db.session_scope() as s:
        art = repo.load_zpd_artifact(s, "racing", version=version)
        stored = zpd.from_dict(art.params)
    states = np.zeros((4, 7))
    states[:, 0], states[:, 3] = [60.0, 140.0, 200.0, 280.0], 20.0
    assert np.allclose(shipped(states), stored(states))
    text = (tmp_path / "zpd_racing.json").read_text()
    assert f"study {calibration_study}" in text
