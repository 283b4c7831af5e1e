"""A small simulated study through a real server process: bot participants (learning synthetic
drivers) take part over the participant API and the control WebSocket, at a bot-only time
scale, from consent to debrief; then `psnlab simulate` and `psnlab power` end to end."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa

from server.config import ROOT
from server.learners import simulate
from tests.support.live_server import LiveServer

PROTOCOL = ROOT / "tests" / "data" / "bots_racing.yaml"


@pytest.fixture
def configured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    from server.config import get_settings

    url = f"sqlite:///{tmp_path / 'bots.sqlite'}"
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    yield url
    get_settings.cache_clear()


def test_bots_take_part_in_a_study_through_the_real_server(configured: str, tmp_path: Path) -> None:
    study_id, task, people, n_trials = simulate.create(PROTOCOL, 3, seed=5)
    assert task == "racing" and n_trials == 3
    server = LiveServer(configured, tmp_path / "server.log").start()
    try:
        # a human's session may not change the time scale; only bot sessions may
        human = server.create_study(str(PROTOCOL), 1)[0]
        for step, payload in (("consent", {"agree": True}), ("instructions", {}), ("controls", {})):
            httpx.post(f"{server.base}/api/p/{human}/steps/{step}", json={"payload": payload})
        r = httpx.post(f"{server.base}/api/p/{human}/trial", json={"time_scale": 4})
        assert r.status_code == 403

        done: list[tuple[str, dict]] = []
        results = asyncio.run(
            simulate.run_bots(server.base, people, 3, 5, 4.0, lambda c, m: done.append((c, m)))
        )
    finally:
        server.stop()
    assert not [r for r in results if isinstance(r, BaseException)], results
    assert len(done) == 3 * n_trials
    eng = sa.create_engine(configured)
    with eng.connect() as c:
        rows = c.execute(
            sa.text(
                "select p.code, p.condition, p.status, p.completion_code, p.is_bot"
                " from participants p where p.study_id = :s"
            ),
            {"s": study_id},
        ).all()
        assert len(rows) == 3 and all(
            r.status == "completed" and r.completion_code and r.is_bot for r in rows
        )
        trials = c.execute(
            sa.text(
                "select t.id, t.phase, t.assistance, t.status, p.condition from trials t join "
                "participants p on p.id = t.participant_id where p.study_id = :s"
            ),
            {"s": study_id},
        ).all()
        assert len(trials) == 9 and all(t.status == "completed" for t in trials)
        for t in trials:
            n, alpha, v2 = c.execute(
                sa.text(
                    "select count(*), avg(alpha), max(vx * vx + vy * vy) from samples "
                    "where trial_id = :i"
                ),
                {"i": t.id},
            ).one()
            assert n == 8 * 60, n  # an 8-second trial of 60 Hz ticks, all stored
            assert v2 > 10.0**2, v2  # the bot drove: over 10 m/s within 8 s of a standing start
            expected = 0.8 if t.assistance == "blended" else 0.0
            assert alpha == pytest.approx(expected, abs=1e-6), (t.assistance, alpha)
        answers = c.execute(
            sa.text(
                "select count(*) from questionnaire_responses q join participants p on "
                "p.id = q.participant_id where p.study_id = :s"
            ),
            {"s": study_id},
        ).scalar()
        assert answers == 3 * 2
    by_code = {r.code: r for r in results}
    for code, cond in people:
        practice = by_code[code].skill_after["practice_s"]
        own_share = (2 + (0.2 if cond == "blended" else 1.0)) / 3  # credit of 1 - alpha
        assert practice == pytest.approx(3 * 8.0 * own_share, rel=0.1), (cond, practice)


def test_psnlab_simulate_and_power_end_to_end(tmp_path: Path) -> None:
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
            str(PROTOCOL),
            "--participants",
            "2",
            "--workers",
            "2",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["finished"] == 2 and summary["failed"] == 0
    out = Path(summary["out"])
    assert out.parent == tmp_path / "results"
    assert (out / "report.html").stat().st_size > 1000
    bots = json.loads((out / "bots.json").read_text())["bots"]
    assert sorted(b["condition"] for b in bots) == ["blended", "none"]
    res = subprocess.run(
        [sys.executable, "-m", "server.cli", "power", "--study", str(summary["study_id"])],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "practice_collisions" in res.stdout and (out / "power.csv").exists()


def test_assisted_parking_bots_park_at_a_bot_time_scale(configured: str, tmp_path: Path) -> None:
    """Faster than real time the parking expert's NMPC must not fall behind the simulated clock:
    with it solving beside the tick at k = 4, blended bots parked in 0 of 6 trials; solving in
    the tick (host.start_trial), the expert's 80 % share parks them."""
    protocol = ROOT / "tests" / "data" / "bots_parking_assisted.yaml"
    study_id, task, people, n_trials = simulate.create(protocol, 2, seed=3)
    assert task == "parking" and n_trials == 2
    server = LiveServer(configured, tmp_path / "server.log").start()
    try:
        results = asyncio.run(simulate.run_bots(server.base, people, 2, 3, 4.0, lambda c, m: None))
    finally:
        server.stop()
    assert not [r for r in results if isinstance(r, BaseException)], results
    with sa.create_engine(configured).connect() as c:
        rows = c.execute(
            sa.text(
                "select t.end_reason, t.metrics from trials t join participants p on "
                "p.id = t.participant_id where p.study_id = :s"
            ),
            {"s": study_id},
        ).all()
    assert len(rows) == 4
    outcomes = [
        (r.end_reason, json.loads(r.metrics) if isinstance(r.metrics, str) else r.metrics)
        for r in rows
    ]
    assert all(reason == "finished" and m["success"] for reason, m in outcomes), outcomes
