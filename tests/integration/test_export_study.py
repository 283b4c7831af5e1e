"""The streamed study export: its files, the wide table, the HTTP byte stream, and bounded
memory on a study of a million samples."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from analysis.synth import SynthSpec, make_database, write_study
from server.storage import db
from server.storage.export import TABLES, export_study, stream_csv

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def racing(db_url: str) -> tuple[str, int]:
    engine = db.make_engine(db_url)
    made = write_study(engine, SynthSpec(task="racing", n_per_condition=2, samples_per_trial=40))
    engine.dispose()
    return db_url, made.study_id


def test_export_writes_every_table_in_both_formats(racing, tmp_path) -> None:
    url, sid = racing
    s = export_study(url, sid, tmp_path, chunk_rows=100)
    for name in TABLES:
        assert (tmp_path / f"{name}.csv").exists() and (tmp_path / f"{name}.parquet").exists()
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["counts"] == s.counts and manifest["study"]["task"] == "racing"
    assert s.counts["samples"] == 6 * 6 * 40 and s.counts["trials"] == 36
    # CSV and Parquet hold the same values
    a = pd.read_parquet(tmp_path / "samples.parquet")
    b = pd.read_csv(tmp_path / "samples.csv")
    assert len(a) == len(b) == s.counts["samples"]
    assert (a["x"].to_numpy() == b["x"].to_numpy()).all()
    trials = pd.read_parquet(tmp_path / "trials.parquet")
    assert {"lap_time_s", "dtw", "jerk", "collisions"} <= set(trials.columns)
    assert "metrics" not in trials.columns


def test_wide_has_one_row_per_participant(racing, tmp_path) -> None:
    url, sid = racing
    export_study(url, sid, tmp_path, formats=("parquet",), tables=("participants_wide",))
    wide = pd.read_parquet(tmp_path / "participants_wide.parquet")
    assert len(wide) == 6 and wide["participant_id"].is_unique
    for col in (
        "baseline1_lap_time_s",
        "baseline2_dtw",
        "practice1_collisions",
        "evaluation2_jerk",
        "q_confidence",
        "q_learned",
    ):
        assert col in wide.columns, col
    assert wide["q_confidence"].dtype.kind == "f" and wide["q_learned"].notna().all()
    trials = pd.read_parquet(
        export_study(url, sid, tmp_path / "t", formats=("parquet",), tables=("trials",)).paths[0]
    )
    one = trials[
        (trials.participant_id == wide.participant_id[0])
        & (trials.phase == "evaluation")
        & (trials.phase_index == 1)
    ]
    assert wide["evaluation2_jerk"][0] == pytest.approx(one["jerk"].iloc[0])


def test_stream_csv_is_the_file(racing, tmp_path) -> None:
    url, sid = racing
    export_study(url, sid, tmp_path, formats=("csv",), chunk_rows=250)
    for table in ("samples", "trials", "participants_wide", "events"):
        streamed = b"".join(stream_csv(url, sid, table, chunk_rows=333))
        assert streamed == (tmp_path / f"{table}.csv").read_bytes(), table
    with pytest.raises(ValueError, match="unknown table"):
        next(stream_csv(url, sid, "secrets"))
    with pytest.raises(LookupError):
        next(stream_csv(url, 12345, "trials"))
    with pytest.raises(ValueError, match="formats"):
        export_study(url, sid, tmp_path, formats=("xlsx",))


_MEASURE = r"""
import json, sys
from server.storage.export import export_study
url, out = sys.argv[1], sys.argv[2]

def status(key):  # kB -> bytes, from the kernel's accounting of this process
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

export_study(url, 1, out + "/warm", tables=("participants", "trials"))  # imports, warm-up
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # reset the peak (VmHWM) to the current RSS
before = status("VmRSS")
s = export_study(url, 1, out + "/full", chunk_rows=50_000)
print(json.dumps({"samples": s.counts["samples"], "before": before, "peak": status("VmHWM")}))
"""


def test_export_of_a_million_samples_has_bounded_memory(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'big.sqlite'}"
    (made,) = make_database(
        url, SynthSpec(task="racing", n_per_condition=10, samples_per_trial=5556)
    )
    assert made.samples >= 1_000_000
    proc = subprocess.run(
        [sys.executable, "-c", _MEASURE, url, str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=500,
        check=True,
    )
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    growth_mb = (m["peak"] - m["before"]) / 1e6
    data_mb = made.samples * 25 * 8 / 1e6  # the samples as float64 numbers: 200 MB
    print(
        f"export of {m['samples']} samples: peak RSS growth {growth_mb:.0f} MB "
        f"(the numbers alone are {data_mb:.0f} MB)"
    )
    assert m["samples"] == made.samples
    assert growth_mb < 0.6 * data_mb
    assert (
        len(pd.read_parquet(tmp_path / "full" / "samples.parquet", columns=["tick"]))
        == made.samples
    )
