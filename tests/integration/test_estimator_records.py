"""Which phi_zpd every trial ran with reaches the analyst: the export's trials and manifest,
`analysis.load` from the database and from the export folder, and the report's table, which
warns when a PSN arm's practice trials ran with more than one estimator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import analysis
from analysis import psn
from analysis.report import build_report
from server.assist import zpd
from server.storage import db, repo
from server.storage.export import export_study
from server.storage.models import Participant
from server.study import engine, estimators
from server.study.protocol import parse_protocol

PROTOCOL = """
name: Records
task: racing
conditions: [psn, none]
assignment: {blocks_of: 1}
texts: {consent: c, instructions: i}
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 2, assistance: condition}
trial: {time_limit_s: 8}
"""


def _other_estimator() -> zpd.ZPDEstimator:
    x = np.zeros((400, 7))
    x[:, 0], x[:, 3] = np.linspace(0, 400, 400), 20.0
    return zpd.LinearZPD().fit(x, 10 + (x[:, 0] > 200), x, np.full(400, 10.0))


def _study(url: str) -> tuple[int, str, str]:
    """A study whose first PSN participant's second practice trial ran on another estimator."""
    with db.session_scope(url) as s:
        other = estimators.store(s, "racing", _other_estimator(), {"source": "lab"})
        study = estimators.create_study(s, parse_protocol(PROTOCOL, "r.yaml"), PROTOCOL, seed=1)
        people = repo.create_participants(s, study, 2)
        v0 = study.estimators["psn"]["sha256"]
        sid, other_sha = study.id, other.sha256
        ids = [p.id for p in people]
    for pid in ids:
        for k in range(3):
            with db.session_scope(url) as s:
                p = s.get_one(Participant, pid)
                p.status, p.current_step = "active", 3 + k
                ctx = engine.context(s, p)
                est = estimators.for_trial(s, ctx.study, p, ctx.trial_spec().assistance)
                if p.condition == "psn" and k == 2:
                    est = estimators.CACHE.get(s, other_sha)
                t = engine.start_trial(s, ctx, "h", est)
                s.flush()
                engine.finish_trial(s, t.id, "completed", "time_limit", {"ticks": 10}, "test")
    return sid, v0, other_sha


def test_the_estimator_of_every_trial_reaches_the_analyst(sqlite_url: str, tmp_path: Path) -> None:
    sid, v0, other = _study(sqlite_url)
    data = analysis.load(sqlite_url, study_id=sid)
    t = data.trials.set_index("trial_id")
    assert set(t["estimator_sha256"]) == {v0, other}
    assert set(t.loc[t["estimator_sha256"] == other, "estimator_version"]) == {1}
    assert {a["sha256"] for a in data.study["estimator_artifacts"]} == {v0, other}
    assert data.study["estimators"]["psn"]["sha256"] == v0

    out = tmp_path / "export"
    export_study(sqlite_url, sid, out, formats=("csv",))
    manifest = json.loads((out / "manifest.json").read_text())
    shipped = [a for a in manifest["study"]["estimator_artifacts"] if a["sha256"] == v0]
    assert shipped and shipped[0]["provenance"]["source"] == "shipped"
    assert "params" not in shipped[0]  # identity, provenance and report; not the weights
    assert "estimator_sha256" in manifest["codebook"]["trials"]
    again = analysis.load(out)
    assert (
        again.trials.set_index("trial_id")["estimator_sha256"].to_dict()
        == t["estimator_sha256"].to_dict()
    )

    rows, warnings = psn.estimators_used(data)
    practice = rows[(rows["condition"] == "psn") & (rows["phase"] == "practice")]
    assert sorted(practice["estimator_version"].tolist()) == [0, 1]
    assert warnings == [
        "The psn arm's PSN practice trials ran with 2 phi_zpd estimators: they are not one "
        "estimator's trials."
    ]
    report = build_report(data, tmp_path / "report")
    html = report.html.read_text()
    assert "estimators the trials ran with" in html and warnings[0].replace("'", "&#x27;") in html
    assert (tmp_path / "report" / "estimators.csv").exists()
