"""`psnlab study create` with protocols over days, as a person runs it (real processes, a real
SQLite file): the retention protocol is created; a session that would open before the one
before it has ended, or a window of 0, is refused with exit status 2 naming the field, and
nothing is written."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import sqlalchemy as sa

from server.testing.harness import run_psnlab

RETENTION = Path("study_protocols/racing_retention.yaml")


def test_the_retention_protocol_is_created(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/x.sqlite"
    res = run_psnlab(
        "study", "create", "--protocol", str(RETENTION), "--links", "2",
        env={**os.environ, "DATABASE_URL": url},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "study 1: High Performance Racing, retention" in res.stdout
    with sa.create_engine(url).connect() as c:
        frozen = c.execute(sa.text("select protocol from studies")).scalar_one()
    assert '"sessions"' in frozen and '"session": 3' in frozen  # frozen flat, each phase's


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("opens_after_h: 24 ", "opens_after_h: -2 ", "sessions.1.opens_after_h"),
        ("window_h: 48        #", "window_h: 0        #", "sessions.1.window_h"),
    ],
)
def test_a_bad_session_exits_2_naming_the_field(
    tmp_path: Path, old: str, new: str, field: str
) -> None:
    text = RETENTION.read_text()
    assert old in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace(old, new, 1))
    url = f"sqlite:///{tmp_path}/x.sqlite"
    res = run_psnlab(
        "study", "create", "--protocol", str(bad), env={**os.environ, "DATABASE_URL": url}
    )
    assert res.returncode == 2
    assert field in res.stderr and str(bad) in res.stderr, res.stderr
    assert not (tmp_path / "x.sqlite").exists()  # validated before the database is touched
