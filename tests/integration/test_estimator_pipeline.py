"""The paper's workflow end to end through the real platform (server process, bots, SQLite):
a simulated calibration study, `psnlab zpd train`, a protocol that names a missing version
refused, a PSN study on the trained version whose every trial records its hash, and a PSN
study whose participants' estimators are refitted during it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa

from server.config import ROOT

DATA = ROOT / "tests" / "data"


def psnlab(url: str, tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "DATABASE_URL": url,
        "PSNLAB_SIMULATE_OUT": str(tmp / "results"),
        "PSNLAB_BOT_TIME_SCALE": "4",
    }
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args],
        capture_output=True,
        text=True,
        cwd=tmp,
        env=env,
        timeout=900,
    )


def rows(url: str, sql: str, **params: object) -> list[sa.Row]:
    with sa.create_engine(url).connect() as c:
        return list(c.execute(sa.text(sql), params).all())


@pytest.fixture
def trained(tmp_path: Path) -> tuple[str, str]:
    """A database with a simulated calibration study and racing version 1 trained on it."""
    url = f"sqlite:///{tmp_path / 'pipeline.sqlite'}"
    sim = psnlab(
        url,
        tmp_path,
        "simulate",
        "--protocol",
        str(DATA / "calibration_short.yaml"),
        "--participants",
        "3",
    )
    assert sim.returncode == 0, sim.stderr[-2000:]
    out = psnlab(
        url,
        tmp_path,
        "zpd",
        "train",
        "--study",
        "1",
        "--task",
        "racing",
        "--out",
        str(tmp_path / "zpd"),
    )
    assert out.returncode == 0, out.stderr
    (sha,) = rows(url, "select sha256 from zpd_artifacts where task='racing' and version=1")[0]
    assert sha in out.stdout and "held-out RMSE" in out.stdout
    assert (tmp_path / "zpd" / "zpd_racing_v1.png").stat().st_size > 10_000
    return url, sha


def test_a_psn_study_runs_on_the_trained_estimator(
    trained: tuple[str, str], tmp_path: Path
) -> None:
    url, sha = trained
    missing = tmp_path / "psn7.yaml"
    missing.write_text((DATA / "psn_estimator_1.yaml").read_text().replace('"1"', '"7"'))
    studies = rows(url, "select count(*) from studies")[0][0]
    out = psnlab(url, tmp_path, "study", "create", "--protocol", str(missing))
    assert out.returncode == 2
    assert "assist.psn.estimator: no racing estimator '7'" in out.stderr
    assert "version 1 (" + sha[:12] in out.stderr and "Traceback" not in out.stderr
    assert rows(url, "select count(*) from studies")[0][0] == studies

    sim = psnlab(
        url,
        tmp_path,
        "simulate",
        "--protocol",
        str(DATA / "psn_estimator_1.yaml"),
        "--participants",
        "2",
    )
    assert sim.returncode == 0, sim.stderr[-2000:]
    psn = rows(
        url,
        "select t.estimator_sha256, t.estimator_version from trials t join studies s on "
        "s.id = t.study_id where s.name like 'PSN on estimator version 1%' and "
        "t.assistance = 'psn'",
    )
    assert len(psn) == 4 and set(psn) == {(sha, 1)}


def test_participants_estimators_are_refitted_during_a_study(
    trained: tuple[str, str], tmp_path: Path
) -> None:
    url, sha = trained
    sim = psnlab(
        url, tmp_path, "simulate", "--protocol", str(DATA / "psn_refit.yaml"), "--participants", "2"
    )
    assert sim.returncode == 0, sim.stderr[-2000:]
    (sid,) = rows(url, "select id from studies where name like 'PSN with refits%'")[0]
    for (pid,) in rows(url, "select id from participants where study_id = :s", s=sid):
        refits = rows(
            url,
            "select e.id, e.payload from events e where e.participant_id = :p and "
            "e.action = 'zpd.refitted' order by e.id",
            p=pid,
        )
        assert len(refits) == 2  # after their 2nd and 4th completed trials
        starts = rows(
            url,
            "select e.id, t.estimator_sha256 from events e join trials t on t.id = e.trial_id "
            "where e.participant_id = :p and e.action = 'trial.started' order by e.id",
            p=pid,
        )
        first_refit = refits[0][0]
        before = {s for eid, s in starts if eid < first_refit}
        after = [s for eid, s in starts if eid > first_refit]
        assert before == {sha} and after and sha not in after
        art = rows(
            url,
            "select participant_id, provenance from zpd_artifacts where sha256 = :h",
            h=after[0],
        )[0]
        assert art[0] == pid and '"prior_sha256": "' + sha in art[1]
