"""What the participant workers' fork server loads (`server.study.preload`): its warm-up (a
racing and a parking simulation built and stepped, PSN's policy acting) runs without scipy's
linear algebra, which numba would otherwise load for every worker, and a worker's scene and
parameters are built without SQLAlchemy, pydantic or Pillow."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from server.config import ROOT

PROBE = """
import json, sys
import server.study.preload
import server.logs, server.storage.samples  # what a worker imports once forked (worker.worker_main)
from numba.np import arraymath
from server.sim import make_task
from server.sim.world import _kept
from server.stream.scene import ParticipantScene
from server.stream.viser_host import ViserHost
from server.assist.params import AssistParams

view = ViserHost()  # what a racing worker builds for its trial (host.py)
ParticipantScene(view.server, make_task("racing").geometry())
AssistParams.from_dict({"alpha": 0.5})
view.stop()
TOP = {"sqlalchemy", "pydantic", "PIL", "imageio"}
print(json.dumps({
    "scipy_linalg": sorted(m for m in sys.modules if m.startswith("scipy.linalg.")
                           and sys.modules[m] is not None),
    "numba_blas": arraymath._HAVE_BLAS,
    "kept": len(_kept),
    "heavy": sorted(m for m in sys.modules if m.split(".")[0] in TOP),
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


def test_the_fork_server_and_its_workers_never_import_sqlalchemy_pydantic_or_pillow(
    probe: dict,
) -> None:
    """Each would sit in the fork server's pages, or a worker's own, and so in every worker's
    resident memory: a worker writes its samples on a DB-API connection of its own
    (`storage.dbapi`, not SQLAlchemy's ~19 MB), its assistance parameters are a dataclass
    (`assist.params`, not a pydantic model, ~8 MB) and its sky is encoded by `stream.png` (not
    viser's imageio and Pillow, ~5 MB)."""
    assert probe["heavy"] == []  # before this, 120-odd SQLAlchemy modules, pydantic's, PIL's
