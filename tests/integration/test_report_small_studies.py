"""The report on studies too small or too plain for some of its results (one condition, one
participant, no finished lap, no PSN trial, no trial yet): it is written and says what it
could not compute, instead of failing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa

import analysis
from analysis.report import NOT_COMPUTED, build_report
from analysis.synth import SynthSpec, make_database
from server.config import ROOT
from server.testing.harness import run_psnlab

DEMO = ROOT / "study_protocols" / "demo.yaml"  # the study `make run` creates: one condition


def synth(url: str, **kw: object) -> int:
    """A generated study (analysis.synth) without the planted exclusions."""
    spec = SynthSpec(
        **{
            "task": "racing",
            "samples_per_trial": 120,
            "seed": 3,
            "exclude_one_participant": False,
            "exclude_one_trial": False,
            **kw,
        }
    )
    (made,) = make_database(url, spec)
    return made.study_id


def report(url: str, sid: int, out: Path) -> tuple[str, list[str]]:
    res = build_report(analysis.load(url, study_id=sid), out)
    return res.html.read_text(), res.not_computed


def psnlab(*args: str, db_url: str) -> subprocess.CompletedProcess[str]:
    return run_psnlab(*args, env={**os.environ, "DATABASE_URL": db_url}, timeout=300)


ONE_CONDITION = (
    f"{NOT_COMPUTED} a pairwise comparison: the study has one condition (PSN), "
    "and Welch's t-test compares two."
)


def test_psnlab_report_on_the_demo_study_after_one_participant(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'demo.sqlite'}"
    sid = synth(url, protocol_path=DEMO, n_per_condition=1, name="Demo (racing)")
    res = psnlab("report", "--study", str(sid), "--out", str(tmp_path / "out"), db_url=url)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    one_person = (
        f"{NOT_COMPUTED} a standard error of PSN: one participant (SE needs at "
        "least 2), so the bars show the mean alone."
    )
    assert ONE_CONDITION in res.stdout and one_person in res.stdout
    doc = (tmp_path / "out" / "report.html").read_text()
    assert "What could not be computed" in doc
    assert ONE_CONDITION.replace("'", "&#x27;") in doc
    assert "with one condition there is no pairwise comparison" in doc
    assert (tmp_path / "out" / "gains_evaluation.png").exists()  # the gains are still shown


def test_psnlab_report_on_the_demo_study_before_anyone_took_part(tmp_path: Path) -> None:
    """`make run`'s demo study (server.commands.ensure_demo) with its one invited participant."""
    url = f"sqlite:///{tmp_path / 'fresh.sqlite'}"
    assert psnlab("db", "upgrade", db_url=url).returncode == 0
    env = {**os.environ, "DATABASE_URL": url}
    subprocess.run(
        [sys.executable, "-c", "from server.commands import ensure_demo; ensure_demo()"],
        cwd=ROOT,
        env=env,
        check=True,
        timeout=120,
    )
    with sa.create_engine(url).connect() as c:
        sid = c.execute(sa.text("select id from studies where name = 'Demo (racing)'")).scalar()
    res = psnlab("report", "--study", str(sid), "--out", str(tmp_path / "out"), db_url=url)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (
        f"{NOT_COMPUTED} a learning gain, a safety total or a test: no trial counts yet "
        "(1 participant(s), 0 trial(s) recorded" in res.stdout
    )
    assert f"{NOT_COMPUTED} what PSN did: the study has no PSN practice trial yet." in res.stdout


def test_one_condition(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    doc, notes = report(url, synth(url, protocol_path=DEMO, n_per_condition=3), tmp_path)
    assert notes == [ONE_CONDITION]  # three participants: everything else is computed
    assert f"<p>{NOT_COMPUTED} a pairwise test; <i>What could not be computed</i>" in doc
    assert "No pairwise difference reached" not in doc


def test_one_participant_per_condition(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    doc, notes = report(url, synth(url, n_per_condition=1), tmp_path)
    assert notes == [
        f"{NOT_COMPUTED} a standard error of Self-practice, Blended SA, PSN: one participant "
        "each (SE needs at least 2), so the bars show the mean alone.",
        f"{NOT_COMPUTED} a pairwise comparison: Welch's t-test needs at least 2 participants "
        "with a value in each of two conditions (so far: Self-practice 1; Blended SA 1; PSN 1).",
    ]
    assert "Holm-corrected within the three pairwise comparisons" in doc


def test_no_finished_lap(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    sid = synth(url, n_per_condition=3)
    engine = sa.create_engine(url)
    trials = sa.table(
        "trials", sa.column("id"), sa.column("metrics", sa.JSON), sa.column("end_reason")
    )
    with engine.begin() as c:  # every trial ran to its time limit without finishing the lap
        for tid, metrics in c.execute(sa.select(trials.c.id, trials.c.metrics)).all():
            metrics = {**metrics, "lap_time_s": None, "task_completed": False}
            c.execute(
                trials.update()
                .where(trials.c.id == tid)
                .values(metrics=metrics, end_reason="time_limit")
            )
    engine.dispose()
    doc, notes = report(url, sid, tmp_path)
    n = 9 * 4  # 9 participants x (2 baseline + 2 evaluation trials)
    assert notes == [
        f"{NOT_COMPUTED} a measured lap time: none of the {n} baseline and evaluation trial(s) "
        "that count has one (lap not finished); each counts at the 180 s time limit, so the "
        "lap time gain says nothing yet.",
        f"{NOT_COMPUTED} 3 Welch's t-test(s) (lap time): both conditions' values are all equal "
        "(zero variance).",
    ]
    assert f"{n} trial(s) were so penalised" in doc


def test_no_psn_trial(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    protocol = ROOT / "tests" / "data" / "bots_racing.yaml"  # conditions none and blended
    doc, notes = report(url, synth(url, protocol_path=protocol, n_per_condition=3), tmp_path)
    assert notes == [f"{NOT_COMPUTED} what PSN did: the study has no PSN practice trial."]
    assert "Holm-corrected within the one pairwise comparison of each metric" in doc


def test_no_trial_that_counts(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    sid = synth(url, n_per_condition=2)
    with sa.create_engine(url).begin() as c:
        c.execute(sa.text("update trials set status = 'aborted'"))
    doc, notes = report(url, sid, tmp_path)
    assert notes == [
        f"{NOT_COMPUTED} a learning gain, a safety total or a test: no trial counts "
        "yet (6 participant(s), 36 trial(s) recorded; a trial counts once it has "
        "completed and is not excluded)."
    ]
    assert "learning_curves" not in doc and 'alt="gains_evaluation"' in doc


def test_psn_trials_without_decisions(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'r.sqlite'}"
    sid = synth(url, protocol_path=DEMO, n_per_condition=2, psn_decisions=False)
    _, notes = report(url, sid, tmp_path)
    assert notes[-1] == (
        f"{NOT_COMPUTED} which beam candidate PSN chose: no PSN decisions were recorded."
    )


@pytest.mark.slow
def test_psnlab_simulate_of_a_one_condition_protocol(tmp_path: Path) -> None:
    """One bot through the real server on the demo's design (8-second trials: no lap)."""
    env = {
        **os.environ,
        "DATABASE_URL": f"sqlite:///{tmp_path / 'sim.sqlite'}",
        "PSNLAB_BOT_TIME_SCALE": "4",
        "PSNLAB_SIMULATE_OUT": str(tmp_path / "results"),
    }
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "simulate",
            "--protocol",
            str(ROOT / "tests" / "data" / "bots_one_condition.yaml"),
            "--participants",
            "1",
            "--workers",
            "1",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert ONE_CONDITION in res.stdout
    assert (
        f"{NOT_COMPUTED} a measured lap time: none of the 2 baseline and evaluation "
        "trial(s) that count has one (lap not finished)" in res.stdout
    )
    out = Path(json.loads(res.stdout.strip().splitlines()[-1])["out"])
    assert "What could not be computed" in (out / "report.html").read_text()
