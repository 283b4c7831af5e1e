"""The `psnlab` command as a person runs it: real processes, a real SQLite file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import sqlalchemy as sa

from server.testing.harness import run_psnlab

ROOT = Path(__file__).resolve().parents[2]


def psnlab(*args: str, db_url: str) -> subprocess.CompletedProcess[str]:
    return run_psnlab(*args, env={**os.environ, "DATABASE_URL": db_url})


def test_help_lists_every_command(tmp_path: Path) -> None:
    out = psnlab("--help", db_url=f"sqlite:///{tmp_path}/x.sqlite").stdout
    for cmd in (
        "serve",
        "db",
        "study",
        "admin",
        "bench",
        "plot",
        "zpd",
        "report",
        "simulate",
        "power",
        "lunar",
    ):
        assert cmd in out


def test_study_create_and_invalid_protocol_writes_nothing(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/s.sqlite"
    ok = psnlab(
        "study", "create", "--protocol", "study_protocols/racing.yaml", "--links", "3", db_url=url
    )
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.count("/p/") == 3
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: x\ntask: racing\nconditions: [psn]\ntexts: {consent: a}\n"
        "phases: [{name: baseline}]\n"
    )
    res = psnlab("study", "create", "--protocol", str(bad), db_url=url)
    assert res.returncode == 2
    assert f"{bad}: texts.instructions: Field required" in res.stderr
    eng = sa.create_engine(url)
    with eng.connect() as c:
        assert c.execute(sa.text("select count(*) from studies")).scalar() == 1
        assert c.execute(sa.text("select count(*) from participants")).scalar() == 3


def test_unreachable_database_is_one_line() -> None:
    res = psnlab("db", "upgrade", db_url="postgresql://u:secret@127.0.0.1:1/none")
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "cannot reach the database" in res.stderr
    assert "Traceback" not in res.stderr and "secret" not in res.stderr


def test_a_benchmark_without_its_test_only_package_says_what_to_install() -> None:
    # as after `make run` alone: Playwright is a test extra. The non-rendering client still
    # measures; the browser's part is skipped with one line saying what to install.
    code = (
        "import sys; sys.modules['playwright'] = None; from server.cli import app; "
        "app(['bench', 'e2e', '--headless-presses', '5', '--json'])"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    hint = [line for line in (res.stdout + res.stderr).splitlines() if "make venv-test" in line]
    assert len(hint) == 1
    assert "Traceback" not in res.stderr
    figures = json.loads(res.stdout.strip().splitlines()[-1])
    assert figures["headless_client_ms_p50"] > 0 and figures["server_path_n"] >= 1
    assert figures["input_to_pose_ms_p50"] is None  # no browser ran


def test_admin_create_and_duplicate(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/a.sqlite"
    first = psnlab("admin", "create", "--username", "ana", "--role", "analyst", db_url=url)
    assert first.returncode == 0 and "one-time password" in first.stdout
    again = psnlab("admin", "create", "--username", "ana", db_url=url)
    assert again.returncode == 2 and "exists already" in again.stderr
    eng = sa.create_engine(url)
    with eng.connect() as c:
        h = c.execute(sa.text("select password_hash from experimenters")).scalar()
    assert h.startswith("$argon2")
