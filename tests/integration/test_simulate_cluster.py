"""`psnlab simulate --cluster ADDRESS`: a simulated study's bots as tasks of a real local Dask
cluster (tests/support/dask_cluster.py), driving against the server the command starts. The
study ends as the local run's does: every bot once, every participant through the protocol, the
same bots (drivers drawn from the same seeds) in the same conditions."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from tests.support.dask_cluster import REPO, LocalCluster, local_cluster

pytest.importorskip("distributed")

PROTOCOL = REPO / "tests" / "data" / "bots_racing.yaml"  # 3 trials of 8 s, none and blended
BOTS = 4


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[LocalCluster]:
    with local_cluster(tmp_path) as c:
        yield c


def _simulate(tmp: Path, *extra: str) -> tuple[dict[str, Any], str]:
    db = f"sqlite:///{tmp / 'sim.sqlite'}"
    env = {
        **os.environ,
        "DATABASE_URL": db,
        "PSNLAB_BOT_TIME_SCALE": "4",
        "PSNLAB_SIMULATE_OUT": str(tmp / "results"),
    }
    tmp.mkdir(parents=True, exist_ok=True)
    args = ["simulate", "--protocol", str(PROTOCOL), "--participants", str(BOTS), "--seed", "4"]
    res = subprocess.run(
        [sys.executable, "-m", "server.cli", *args, *extra],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    return summary, db


def _trials(db: str, study_id: int) -> list[Any]:
    with sa.create_engine(db).connect() as c:
        return list(
            c.execute(
                sa.text(
                    "select p.code, p.status, t.phase, t.status as trial_status from "
                    "participants p join trials t on t.participant_id = p.id "
                    "where p.study_id = :s order by p.code, t.id"
                ),
                {"s": study_id},
            )
        )


def _bots(summary: dict[str, Any]) -> list[dict[str, Any]]:
    return list(json.loads((Path(summary["out"]) / "bots.json").read_text())["bots"])


def test_a_simulated_study_on_the_cluster_ends_as_the_local_one(
    tmp_path: Path, cluster: LocalCluster
) -> None:
    remote, remote_db = _simulate(tmp_path / "remote", "--cluster", cluster.address)
    local, local_db = _simulate(tmp_path / "local", "--workers", "2")
    assert remote["finished"] == local["finished"] == BOTS
    assert remote["failed"] == local["failed"] == 0

    for summary, db in ((remote, remote_db), (local, local_db)):
        rows = _trials(db, summary["study_id"])
        by_code: dict[str, list[Any]] = {}
        for r in rows:
            by_code.setdefault(r.code, []).append(r)
        # every participant once through the whole protocol: 3 completed trials, none twice
        assert len(by_code) == BOTS
        for trials in by_code.values():
            assert [t.phase for t in trials] == ["baseline", "practice", "evaluation"]
            assert all(t.status == "completed" and t.trial_status == "completed" for t in trials)

    here, there = _bots(local), _bots(remote)
    assert len({b["code"] for b in there}) == BOTS
    # The same study seed draws the same assignment and the same drivers, wherever they run;
    # what they then learn depends on the server's ticks and is not compared.
    assert [b["condition"] for b in there] == [b["condition"] for b in here]
    assert [b["skill_before"] for b in there] == [b["skill_before"] for b in here]
    assert all(len(b["trials"]) == 3 for b in there)
    assert json.loads((Path(remote["out"]) / "bots.json").read_text())["cluster"] == (
        cluster.address
    )
