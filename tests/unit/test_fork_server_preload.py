"""What the participant workers' fork server loads (`server.study.preload`): its warm-up (a
racing and a parking simulation built and stepped, PSN's policy acting) runs without scipy's
linear algebra, which numba would otherwise load for every worker, and without SQLAlchemy."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from server.config import ROOT

PROBE = """
import json, sys
import server.study.preload
import server.logs, server.storage.samples  # what a worker imports once forked (host._child_main)
from numba.np import arraymath
from server.sim.world import _kept
print(json.dumps({
    "scipy_linalg": sorted(m for m in sys.modules if m.startswith("scipy.linalg.")
                           and sys.modules[m] is not None),
    "numba_blas": arraymath._HAVE_BLAS,
    "kept": len(_kept),
    "sqlalchemy": sorted(m for m in sys.modules if m.split(".")[0] == "sqlalchemy"),
}))
"""


@pytest.fixture(scope="module")
def probe() -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_fork_server_warms_up_without_scipys_linear_algebra(probe: dict) -> None:
    assert probe["scipy_linalg"] == []  # before this, scipy.linalg's 40-odd modules
    assert probe["numba_blas"] is False
    assert probe["kept"] == 1  # the warm-up reached its end: racing's world kept


def test_the_fork_server_and_its_workers_never_import_sqlalchemy(probe: dict) -> None:
    """A worker writes its samples on a DB-API connection of its own (`storage.dbapi`):
    SQLAlchemy (~19 MB) would otherwise sit in the fork server's pages and so in every
    worker's resident memory."""
    assert probe["sqlalchemy"] == []  # before this, its 120-odd modules
