"""`psnlab lunar` from the command line, in a small configuration (1 seed, 2 episodes, the
default 2 workers): every method of the study is in results.csv, and PSN's rows and blended's
name one shared policy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd

from server.assist.psn_discrete import PI_SHARED
from server.learners.lunar.methods import ABLATIONS, METHODS, PSN_METHODS

PSNLAB = Path(sys.executable).with_name("psnlab")


def test_psnlab_lunar_writes_every_method_and_one_pi_shared(tmp_path: Path) -> None:
    out = tmp_path / "lunar"
    done = subprocess.run(
        [str(PSNLAB), "lunar", "--seeds", "1", "--episodes", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    results = pd.read_csv(out / "results.csv")
    assert set(results.method) == set(METHODS)
    assert set(ABLATIONS) <= set(results.method)
    shared = results[results.method.isin([*PSN_METHODS, "blended", "blended_matched"])]
    assert set(shared.pi_shared) == {PI_SHARED}
    assert (out / "lunar_results.png").exists()
