"""`psnlab lunar --cluster ADDRESS` on a real local Dask cluster (tests/support/dask_cluster.py:
a scheduler and two workers started as separate processes on 127.0.0.1 with Dask's own
commands). The students' results equal the local run's, and with one worker
killed while it runs a student the study still ends with each (method, seed) exactly once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

from tests.support.dask_cluster import REPO, LocalCluster, local_cluster
from tests.support.waiting import wait_until

pytest.importorskip("distributed")

PSNLAB = Path(sys.executable).parent / "psnlab"
KEY = ["method", "seed"]
# Everything a student's run decides: its returns, landings, crashes and steps (not wall_s).
COLUMNS = [
    "method",
    "seed",
    "episodes",
    "unassisted_return",
    "landing_rate",
    "assisted_return",
    "assisted_landing_rate",
    "crashes",
    "training_return",
    "alpha_mean",
    "env_steps",
]


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[LocalCluster]:
    with local_cluster(tmp_path) as c:
        yield c


def _lunar(out: Path, *extra: str, episodes: int = 2) -> list[str]:
    return [
        str(PSNLAB),
        "lunar",
        "--seeds",
        "2",
        "--episodes",
        str(episodes),
        "--methods",
        "none,blended",
        "--out",
        str(out),
        *extra,
    ]


def _rows(out: Path) -> pd.DataFrame:
    r = pd.read_csv(out / "results.csv")
    return r[COLUMNS].sort_values(KEY).reset_index(drop=True)


def _run(args: list[str]) -> None:
    done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]


def test_the_cluster_writes_the_local_rows(tmp_path: Path, cluster: LocalCluster) -> None:
    _run(_lunar(tmp_path / "local"))
    _run(_lunar(tmp_path / "remote", "--cluster", cluster.address))
    local, remote = _rows(tmp_path / "local"), _rows(tmp_path / "remote")
    assert len(remote) == 4 and not remote.duplicated(KEY).any()
    # Bit for bit: a student is a pure function of (method, seed, config), run with one torch
    # and one BLAS thread, the same code and libraries on the same machine, so the floats are
    # the same floats (measured equal here; no tolerance needed).
    pd.testing.assert_frame_equal(local, remote, check_exact=True)


def test_a_worker_killed_mid_task_leaves_each_student_once(
    tmp_path: Path, cluster: LocalCluster
) -> None:
    from distributed import Client

    out = tmp_path / "remote"
    # Students of 40 episodes take seconds each, so w0 is caught while it runs one.
    run = subprocess.Popen(
        _lunar(out, "--cluster", cluster.address, episodes=40),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        with Client(cluster.address, set_as_default=False) as client:

            def w0_busy() -> bool:
                names = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
                return any(names.get(a) == "w0" and keys for a, keys in client.processing().items())

            wait_until(w0_busy, timeout=120, what="a student processing on w0", interval=0.1)
            finished = (
                len(pd.read_csv(out / "results.csv")) if (out / "results.csv").exists() else 0
            )
            assert finished < 4  # the study was still under way
            os.killpg(cluster.workers["w0"].pid, signal.SIGKILL)
            cluster.workers["w0"].wait(timeout=20)
            wait_until(
                lambda: len(client.scheduler_info()["workers"]) == 1,
                timeout=60,
                what="the scheduler saw w0 leave",
                interval=0.2,
            )
        stdout, stderr = run.communicate(timeout=600)
        assert run.returncode == 0, stderr.decode()[-3000:]
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(timeout=20)
    rows = _rows(out)
    assert sorted(zip(rows.method, rows.seed, strict=True)) == [
        ("blended", 0),
        ("blended", 1),
        ("none", 0),
        ("none", 1),
    ]
    # The student retried on w1 is the same pure function: its row is the local run's.
    _run(_lunar(tmp_path / "local", episodes=40))
    pd.testing.assert_frame_equal(_rows(tmp_path / "local"), rows, check_exact=True)


SWEEP = """\
study: lunar
seeds: 2
episodes: 2
grid:
  method: [blended]
  alpha: [0.1, 0.3]
"""


def _sweep_rows(out: Path) -> pd.DataFrame:
    r = pd.read_csv(out / "sweep.csv").drop(columns=["wall_s"])
    return r.sort_values(["params", "seed"]).reset_index(drop=True)


def test_a_two_point_sweep_gives_equal_tables(tmp_path: Path, cluster: LocalCluster) -> None:
    grid = tmp_path / "sweep.yaml"
    grid.write_text(SWEEP)
    local, remote = tmp_path / "local", tmp_path / "remote"
    _run([str(PSNLAB), "sweep", "--grid", str(grid), "--out", str(local)])
    _run(
        [
            str(PSNLAB),
            "sweep",
            "--grid",
            str(grid),
            "--out",
            str(remote),
            "--cluster",
            cluster.address,
        ]
    )
    rows = _sweep_rows(remote)
    assert len(rows) == 4 and not rows.duplicated(["params", "seed"]).any()
    assert set(rows.param_alpha) == {0.1, 0.3}
    # Bit for bit, as the study's rows above: every task is pure and single-threaded.
    pd.testing.assert_frame_equal(_sweep_rows(local), rows, check_exact=True)
    pd.testing.assert_frame_equal(
        pd.read_csv(local / "summary.csv"), pd.read_csv(remote / "summary.csv"), check_exact=True
    )
    assert len(pd.read_csv(remote / "summary.csv")) == 2
    assert (remote / "sweep.png").stat().st_size > 10_000
    # A rerun finds every row done and adds none.
    _run(
        [
            str(PSNLAB),
            "sweep",
            "--grid",
            str(grid),
            "--out",
            str(remote),
            "--cluster",
            cluster.address,
        ]
    )
    assert len(pd.read_csv(remote / "sweep.csv")) == 4
