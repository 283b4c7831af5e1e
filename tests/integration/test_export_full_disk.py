"""The study export on a full disk: 503 with Retry-After, nothing left behind, and the same
export answers 200 once space is freed. The disk is a real one: a 1 MiB tmpfs filled to the
last byte, where the export writes its scratch files."""

from __future__ import annotations

import errno
import io
import os
import subprocess
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.integration.admin_support import AdminEnv, make_env


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    mnt = tmp_path / "disk"
    mnt.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:  # not root: this machine cannot make a small disk for the test
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=True)


def _fill(disk: Path) -> Path:
    """Write to the disk until it has no byte left."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            try:
                os.write(fd, b"\0" * 4096)
            except OSError as e:
                assert e.errno == errno.ENOSPC
                break
    finally:
        os.close(fd)
    return filler


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def test_the_export_on_a_full_disk_answers_503_and_later_200(
    env: AdminEnv, small_disk: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(small_disk))  # the export's scratch files
    filler = _fill(small_disk)
    ana, sid = env.client("ana"), env.study_id
    r = ana.get(f"/api/admin/studies/{sid}/export.zip", params={"format": "csv"})
    assert r.status_code == 503, r.text
    assert int(r.headers["Retry-After"]) > 0 and "disk is full" in r.json()["detail"]
    assert [p.name for p in small_disk.iterdir()] == ["filler"]  # no scratch files left
    # the server goes on: the streamed tables need no scratch space
    assert ana.get(f"/api/admin/studies/{sid}/export/participants.csv").status_code == 200
    filler.unlink()
    r = ana.get(f"/api/admin/studies/{sid}/export.zip", params={"format": "csv"})
    assert r.status_code == 200
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        assert "manifest.json" in z.namelist()
