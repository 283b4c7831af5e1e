"""`psnlab matched-alpha` on a real SQLite file: the quantiles of the alpha' that the study's
PSN trials applied (completed ones, of participants and trials not excluded; no other mode's),
printed as the protocol section a blended_matched arm takes; exit status 2 for an unknown study
or one without PSN ticks. And a study with a blended_matched arm freezes its estimator as it
freezes blended's."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from server.assist.params import AssistParams
from server.cli import app
from server.config import ROOT, get_settings
from server.storage import db, repo
from server.storage.models import SAMPLE_COLUMNS, Trial
from server.storage.samples import write_rows
from server.study import estimators
from server.study.matched_alpha import quantile_samples
from server.study.protocol import load_protocol, parse_protocol

PILOT = """
name: pilot
task: racing
conditions: [psn, blended]
texts: {consent: c, instructions: i}
phases:
  - {name: practice, trials: 2, assistance: condition}
"""


@pytest.fixture
def url(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """The migrated SQLite file as the command's configured database."""
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    yield sqlite_url
    get_settings.cache_clear()


def rows(trial_id: int, alphas: np.ndarray) -> list[tuple]:
    out = []
    for k, a in enumerate(alphas):
        vals: dict[str, object] = dict.fromkeys(SAMPLE_COLUMNS, 0.0)
        vals.update(
            trial_id=trial_id,
            tick=k,
            t=k / 60,
            alpha=float(a),
            phi_zpd=None,
            collision=False,
            candidate=None,
            goal_x=None,
            goal_y=None,
        )
        out.append(tuple(vals[c] for c in SAMPLE_COLUMNS))
    return out


def pilot(url: str, trials: list[tuple[str, str, bool, bool, np.ndarray]]) -> int:
    """A study whose participants drove `trials` (mode, status, trial excluded, participant
    excluded, the alpha of each tick), one participant each; returns its id."""
    model = parse_protocol(PILOT)
    written = []
    with db.session_scope(url) as s:
        study = estimators.create_study(s, model, PILOT, seed=1)
        people = repo.create_participants(s, study, len(trials))
        for k, (p, (mode, status, excluded, p_excluded, alphas)) in enumerate(
            zip(people, trials, strict=True)
        ):
            p.excluded = p_excluded
            t = Trial(
                participant_id=p.id,
                study_id=study.id,
                task="racing",
                phase="practice",
                phase_index=0,
                seq=k,
                assistance=mode,
                status=status,
                excluded=excluded,
                metrics={},
            )
            s.add(t)
            s.flush()
            written.append((t.id, alphas))
        sid = study.id
    for tid, alphas in written:
        write_rows(db.engine_for(url), rows(tid, alphas))
    return sid


def run(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, ["matched-alpha", *args])
    return res.exit_code, res.stdout, res.stderr


def test_it_prints_the_quantiles_of_the_psn_ticks_that_count(url: str) -> None:
    rng = np.random.default_rng(0)
    counted = [0.1 + 0.7 * (1 - rng.beta(0.6, 2.0, n)) for n in (600, 420)]  # in [0.1, 0.8]
    sid = pilot(
        url,
        [
            ("psn", "completed", False, False, counted[0]),
            ("psn", "completed", False, False, counted[1]),
            ("psn", "completed", True, False, np.full(300, 0.01)),  # an excluded trial
            ("psn", "completed", False, True, np.full(300, 0.02)),  # an excluded participant
            ("psn", "interrupted", False, False, np.full(300, 0.03)),  # cut short
            ("blended", "completed", False, False, np.full(300, 0.8)),  # not PSN's alpha'
        ],
    )
    code, out, err = run("--study", str(sid), "--quantiles", "11")
    assert code == 0, err
    pooled = np.concatenate(counted)
    expect = quantile_samples(pooled, 11)
    assert expect == tuple(round(float(q), 3) for q in np.quantile(pooled, np.linspace(0, 1, 11)))
    summary = out.splitlines()[0]
    assert summary.startswith(f"# study {sid}: ") and "1020 ticks of 2 trial(s)" in summary
    assert f"mean {pooled.mean():.3f}" in summary and "11 quantiles at 0, 0.1, ..., 1" in summary
    section = yaml.safe_load(out)["assist"]["blended_matched"]
    assert tuple(section["alpha_samples"]) == expect and len(expect) == 11
    assert AssistParams.from_dict(section).alpha_samples == expect  # pastes into a protocol
    assert min(expect) > 0.03  # none of the ticks that do not count
    code, out, _ = run("--study", str(sid))  # 21 by default
    section = yaml.safe_load(out)["assist"]["blended_matched"]
    assert code == 0 and len(section["alpha_samples"]) == 21


def test_an_unknown_study_or_one_without_psn_ticks_exits_2(url: str) -> None:
    code, out, err = run("--study", "41")
    assert code == 2 and out == "" and "psnlab: no study 41" in err
    sid = pilot(url, [("blended", "completed", False, False, np.full(60, 0.8))])
    code, out, err = run("--study", str(sid))
    assert code == 2 and out == ""
    assert f"study {sid} has no recorded tick of a completed, non-excluded PSN trial" in err


def test_a_study_with_the_arm_freezes_its_estimator_as_blended_s(url: str) -> None:
    model, text = load_protocol(ROOT / "study_protocols" / "racing_matched.yaml")
    with db.session_scope(url) as s:
        study = estimators.create_study(s, model, text)
        frozen = study.estimators
        v0 = repo.load_zpd_artifact(s, "racing", 0)
        assert v0 is not None
        p = repo.create_participants(s, study, 1)[0]
        est = estimators.for_trial(s, study, p, "blended_matched")
    ref = {"sha256": v0.sha256, "version": 0}
    assert frozen == {m: ref for m in ("blended", "psn", "blended_matched")}
    assert est.sha256 == v0.sha256
