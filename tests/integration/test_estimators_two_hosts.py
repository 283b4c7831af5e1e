"""Two app hosts on one PostgreSQL: a study made on host A with a lab's own phi_zpd estimator
runs its PSN trial on host B, which loads that estimator from the database and records its
hash on the trial."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import sqlalchemy as sa

from server.assist import zpd
from server.storage import db
from server.study import estimators
from server.testing.harness import LiveServer
from tests.support.scripted import Scripted

PROTOCOL = """
name: PSN across hosts
task: racing
conditions: [psn]
texts: {consent: c, instructions: i}
phases: [{name: practice, trials: 1, assistance: condition}]
trial: {time_limit_s: 4, countdown_s: 0, reconnect_grace_s: 20}
assist:
  psn: {estimator: "1"}
"""


def _lab_estimator() -> zpd.ZPDEstimator:
    rng = np.random.default_rng(2)
    x = np.zeros((500, 7))
    x[:, 0], x[:, 3] = rng.uniform(0, 500, 500), 25.0
    return zpd.LinearZPD().fit(x, 10 + (np.abs(x[:, 0] - 200) < 50), x, np.full(500, 10.0))


def test_a_study_made_on_one_host_runs_on_another_with_its_estimator(
    pg_url: str, tmp_path: Path
) -> None:
    with db.session_scope(pg_url) as s:
        art = estimators.store(s, "racing", _lab_estimator(), {"source": "lab"})
        assert art.version == 1
        sha = art.sha256
    protocol = tmp_path / "psn.yaml"
    protocol.write_text(PROTOCOL)
    a, b = (LiveServer(pg_url, tmp_path / f"host_{n}.log", {"PSNLAB_VIEWS": "false"}) for n in "ab")
    (code,) = a.create_study(str(protocol), 1)
    b.start()
    try:
        p = Scripted(b.base, code)
        p.to_first_trial()
        asyncio.run(p.drive(30, until_end=True))
    finally:
        b.stop()
    with sa.create_engine(pg_url).connect() as c:
        ((status, host, trial_sha, version, frozen),) = c.execute(
            sa.text(
                "select t.status, t.host, t.estimator_sha256, t.estimator_version, s.estimators "
                "from trials t join studies s on s.id = t.study_id"
            )
        ).all()
    assert status == "completed" and host.endswith(f":{b.port}")
    assert (trial_sha, version) == (sha, 1)
    assert frozen["psn"] == {"sha256": sha, "version": 1}
