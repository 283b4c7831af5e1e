"""Training phi_zpd on recorded trials, through a real (SQLite) database: the paper's training
set (rho_sa from fixed-alpha trials), the quality report by participant, the refusal of too
little data, the one failure penalty, and the maintainer's export of a shipped default."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from server.assist import train, zpd
from server.storage import db, repo
from server.storage.models import ZpdArtifact
from server.study import estimators
from server.study.protocol import parse_protocol
from tests.support.calibration import make_calibration

ROOT = Path(__file__).resolve().parents[2]


def _train(url: str, sid: int, **kw: bool) -> ZpdArtifact:
    with db.session_scope(url) as s:
        art = estimators.train_from_study(s, sid, "racing", **kw)
        s.expunge(art)
        return art


def test_training_stores_a_version_with_hash_provenance_and_report(sqlite_url: str) -> None:
    sid = make_calibration(sqlite_url, 3, ("blended", "none", "blended", "none"))
    art = _train(sqlite_url, sid)
    assert art.version == 1 and art.kind == "linear" and art.features == "linear:psn_park"
    assert art.sha256 == zpd.content_sha256(art.params)
    prov = art.provenance
    assert prov["source"] == "trained" and prov["study_id"] == sid and prov["code_version"]
    assert len(prov["trials"]) == 12 and prov["n_assisted_participants"] == 3
    rep = art.report
    assert rep["grouped_by"] == "participant" and rep["folds"] == 3
    for name in ("rho_sa", "rho_ua"):
        key = "n_unassisted_states" if name == "rho_ua" else "n_assisted_states"
        assert rep[name]["participants"] == 3 and rep[name]["states"] == prov[key]
        assert np.isfinite(rep[name]["rmse"])
    assert 0 < rep["phi_positive_share"] < 1
    est = zpd.from_dict(art.params)
    s = np.zeros((3, 7))
    s[:, 0] = [60.0, 140.0, 280.0]  # long before, just before, long after the crash zone
    s[:, 3] = 20.0
    phi = est(s)
    # assistance pays off just before the crash zone, not where both conditions drive alike
    assert phi[1] > phi[0] + 0.3 and phi[1] > phi[2] + 0.3
    # the same data train the same content: one artifact, not a second version
    assert _train(sqlite_url, sid).sha256 == art.sha256
    with db.session_scope(sqlite_url) as s:
        assert [a.version for a in repo.zpd_artifacts(s, "racing")] == [0, 1]


def test_held_out_error_is_by_participant(sqlite_url: str) -> None:
    """A participant held out is predicted by the others: their own noise is not learned.
    Returns made of one participant's private noise give a held-out R^2 near or below 0."""
    rng = np.random.default_rng(0)
    sa, ua = train.Dataset.empty(), train.Dataset.empty()
    parts = []
    for person in range(4):
        x = np.zeros((200, 7))
        x[:, 0], x[:, 3] = np.linspace(0, 600, 200), 20.0
        parts.append((x, rng.normal(size=200) * 5 + 10 * person, np.full(200, person)))
    sa = train._joined(parts)
    ua = train._joined([(x, r - 1, g) for x, r, g in parts])
    rep = train.cross_validate("racing", sa, ua)
    # a participant's offset is theirs alone: the others cannot predict it
    assert rep["rho_sa"]["r2"] < 0.1 and rep["folds"] == 4


def test_too_little_data_is_refused_and_nothing_is_stored(sqlite_url: str) -> None:
    sid = make_calibration(sqlite_url, 1, ("blended", "none"))
    with pytest.raises(train.TooLittleData, match="rho_sa .* 1 participant"):
        _train(sqlite_url, sid)
    with db.session_scope(sqlite_url) as s:
        assert [a.version for a in repo.zpd_artifacts(s, "racing")] == [0]


def test_psn_trials_feed_rho_sa_only_when_asked(sqlite_url: str) -> None:
    sid = make_calibration(sqlite_url, 3, ("psn", "none", "blended", "none"))
    plain = _train(sqlite_url, sid)
    pooled = _train(sqlite_url, sid, include_psn=True)
    n_blended = plain.provenance["n_assisted_states"]
    assert pooled.provenance["n_assisted_states"] == 2 * n_blended
    assert plain.provenance["options"]["include_psn"] is False
    trials = pd.DataFrame(
        {"trial_id": [1, 2, 3], "assistance": ["psn", "blended", "none"], "metrics": [{}] * 3}
    )
    assert train._split(trials, include_psn=False) == ({2}, {3})
    assert train._split(trials, include_psn=True) == ({1, 2}, {3})


def test_training_and_the_analysis_read_one_failure_penalty() -> None:
    """A failed parking attempt counts as the protocol's time limit in the estimator's labels
    and in the learning gains alike."""
    from types import SimpleNamespace

    from analysis import gains

    text = (ROOT / "study_protocols" / "parking.yaml").read_text()
    proto = parse_protocol(text.replace("time_limit_s: 180", "time_limit_s: 77"), "p.yaml")
    assert proto.failure_penalty_s() == 77.0
    failed = {"parking_time_s": None, "success": False}
    assert train.parking_time(failed, proto.failure_penalty_s()) == 77.0
    data = SimpleNamespace(study={"protocol": proto.model_dump(mode="json")})
    assert gains.time_limit_s(data) == 77.0  # type: ignore[arg-type]


def test_exporting_a_default_changes_no_database(
    sqlite_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`zpd export-default`: the stored estimator becomes the file shipped with the code; a
    database that holds a version 0 keeps it (its studies cannot feel the change)."""
    from server import commands
    from server.config import get_settings

    sid = make_calibration(sqlite_url, 3, ("blended", "none", "blended", "none"))
    art = _train(sqlite_url, sid)
    with db.session_scope(sqlite_url) as s:
        before = repo.load_zpd_artifact(s, "racing", 0).sha256
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    monkeypatch.setattr(zpd, "DATA_DIR", tmp_path)
    try:
        commands.zpd_export_default("racing", "1")
    finally:
        get_settings.cache_clear()
    shipped = zpd.shipped("racing")
    assert zpd.content_sha256(shipped["estimator"]) == art.sha256
    assert shipped["provenance"]["study_id"] == sid
    with db.session_scope(sqlite_url) as s:
        estimators.ensure_shipped(s)
        assert repo.load_zpd_artifact(s, "racing", 0).sha256 == before
