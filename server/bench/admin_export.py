"""`python -m server.bench.admin_export [--samples N] [--json]`: the dashboard's export of a big
study, through the real HTTP routes of a real server process, with the server's memory.

A generated racing study of about N samples (default 1.2 M) in SQLite; an experimenter logs in
and downloads (1) `samples.csv`, streamed chunk by chunk by `export.stream_csv`, and (2) the
Parquet zip of every table (`export.export_study`, chunked). The server's resident memory is
read from /proc before and its high-water mark (VmHWM) after each download: the claim is that
the export's memory does not grow with the samples."""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from server.bench.report import emit


def _mem_mb(pid: int) -> dict[str, float]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def main(samples: int = 1_200_000, json_out: bool = False) -> dict:
    from analysis.synth import SynthSpec, samples_per_trial_for, write_study
    from server.security import hash_password
    from server.storage import db, repo
    from server.testing.harness import LiveServer

    with tempfile.TemporaryDirectory(prefix="psnlab-bench-export-") as tmp:
        url = f"sqlite:///{tmp}/bench.sqlite"
        t0 = time.perf_counter()
        db.upgrade(url)
        engine = db.make_engine(url)
        n_part, trials = 30, 6  # racing: baseline, practice, evaluation trials of 3 conditions
        spec = SynthSpec(
            task="racing",
            n_per_condition=n_part // 3,
            seed=0,
            samples_per_trial=samples_per_trial_for(samples, n_part, trials),
        )
        made = write_study(engine, spec)
        engine.dispose()
        with db.session_scope(url) as s:
            repo.create_experimenter(s, "bench", hash_password("bench-password-1"), "analyst")
            repo.log_event(s, "experimenter:bench", "account.password_changed")
        t_gen = time.perf_counter() - t0

        server = LiveServer(url, Path(tmp) / "server.log").start()
        rows: list[dict[str, Any]] = []
        try:
            assert server.proc is not None  # start() returned: it runs
            pid = server.proc.pid
            with httpx.Client(base_url=server.base, timeout=600) as c:
                c.post(
                    "/api/admin/login", json={"username": "bench", "password": "bench-password-1"}
                ).raise_for_status()
                for name, path in (
                    (
                        "samples.csv (streamed)",
                        f"/api/admin/studies/{made.study_id}/export/samples.csv",
                    ),
                    (
                        "all tables, Parquet zip",
                        f"/api/admin/studies/{made.study_id}/export.zip?format=parquet",
                    ),
                ):
                    before = _mem_mb(pid)
                    t0 = time.perf_counter()
                    size = lines = 0
                    with c.stream("GET", path) as r:
                        r.raise_for_status()
                        for chunk in r.iter_bytes():
                            size += len(chunk)
                            lines += chunk.count(b"\n")
                    after = _mem_mb(pid)
                    rows.append(
                        {
                            "export": name,
                            "seconds": time.perf_counter() - t0,
                            "mb": size / 1e6,
                            "csv_lines": lines if "csv" in name else None,
                            "rss_before_mb": before["VmRSS"],
                            "peak_rss_mb": after["VmHWM"],
                        }
                    )
        finally:
            server.stop()
    summary = {
        "samples": made.samples,
        "generate_s": round(t_gen, 1),
        "server_rss_before_mb": round(rows[0]["rss_before_mb"], 1),
        "server_peak_rss_mb": round(max(r["peak_rss_mb"] for r in rows), 1),
        "samples_csv_s": round(rows[0]["seconds"], 1),
        "parquet_zip_s": round(rows[1]["seconds"], 1),
    }
    return emit("admin_export", rows, summary, json_out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_200_000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    os.environ.setdefault("PSNLAB_LOG_JSON", "true")
    main(a.samples, a.json)
