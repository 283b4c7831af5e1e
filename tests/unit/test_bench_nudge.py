"""`psnlab bench nudge`: its regions are drawn by a rule that reads the track or the approach
region only, `candidates_through` counts what the docstring says, and a reduced run prints the
per-region list in its JSON line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server.bench import nudge
from server.control.racing_expert import prepared_lines
from server.sim.parking import N_CANDIDATES, ParkingTask
from server.sim.racing import RacingTask

KEYS = {
    "task",
    "region",
    "n_candidates",
    "candidates_through",
    "share_psn",
    "share_blended",
    "diff_ci95_low",
    "diff_ci95_high",
}


def test_racing_regions_are_seeded_bands_on_the_drivable_surface() -> None:
    track = RacingTask().track
    regions = nudge.racing_regions(track)
    assert regions == nudge.racing_regions(track)  # the same every run
    assert len(regions) >= 5
    for r in regions:
        assert 60.0 <= r.length <= 120.0 and 2.0 <= r.d_hi - r.d_lo <= 4.0
        assert r.d_lo >= -(6.0 - nudge.CAR_HALF_WIDTH_M) and r.d_hi <= 6.0 - 1.0


def test_candidates_through_counts_the_laps_with_a_point_in_the_region() -> None:
    task = RacingTask()
    track = task.track
    lines = prepared_lines(task, 1.5)[:5]
    # a thin band around lap 2's own offset over 4 m: lap 2 passes, and we count by brute force
    idx, d = track.project(lines[2][:, :2])
    k = len(lines[2]) // 3
    s0 = float(track.progress(idx[k])) - 2.0
    band = nudge.TrackPatch(s0, 4.0, float(d[k]) - 0.05, float(d[k]) + 0.05)
    expect = []
    for j, ln in enumerate(lines):
        i, dj = track.project(ln[:, :2])
        along = (track.progress(i) - s0) % track.length < 4.0
        if np.any(along & (dj >= band.d_lo) & (dj <= band.d_hi)):
            expect.append(j)
    assert 2 in expect
    assert nudge.laps_through(task, band) == expect
    # the whole width over 100 m: every lap; beyond the laps' corridor (1.5 m inside): none
    assert nudge.laps_through(task, nudge.TrackPatch(s0, 100.0, -6.0, 6.0)) == [0, 1, 2, 3, 4]
    assert nudge.laps_through(task, nudge.TrackPatch(s0, 100.0, 4.6, 6.0)) == []


def test_parking_regions_and_the_cells_in_them() -> None:
    regions = nudge.parking_regions()
    assert regions == nudge.parking_regions() and len(regions) >= 3
    (x0, x1), (y0, y1) = nudge.PARKING_BOX
    cands = ParkingTask().parking_start_candidates[:, :2]
    for r in regions:
        assert x0 <= r.x_lo < r.x_hi <= x1 and y0 <= r.y_lo < r.y_hi <= y1
        inside = [
            i for i, (x, y) in enumerate(cands) if r.x_lo <= x <= r.x_hi and r.y_lo <= y <= r.y_hi
        ]
        assert nudge.cells_in(r) == inside
    assert nudge.cells_in(nudge.StreetBox(x0, x1, y0, y1)) == list(range(N_CANDIDATES))
    assert nudge.cells_in(nudge.StreetBox(10.8, 12.2, 4.15, 4.45)) == [17]  # (11.5, 4.3)


def test_must_show_reads_only_the_regions_some_candidates_pass_through() -> None:
    def entry(task: str, through: int, n: int, lo: float) -> dict[str, object]:
        return {"task": task, "candidates_through": through, "n_candidates": n, "diff_ci95_low": lo}

    ok = [entry("racing", 2, 5, 0.01), entry("racing", 5, 5, -0.2), entry("parking", 1, 18, 0.1)]
    m = nudge.must_show(ok)
    assert m["racing_partial_regions"] == 1 and m["psn_ahead_in_every_partial_region"]
    bad = [*ok, entry("parking", 3, 18, -0.05)]
    m = nudge.must_show(bad)
    assert m["parking_partial_regions"] == 2 and m["parking_partial_regions_psn_ahead"] == 1
    assert not m["psn_ahead_in_every_partial_region"]
    assert not nudge.must_show([ok[0]])["psn_ahead_in_every_partial_region"]  # no parking one


def test_a_reduced_run_prints_every_region_in_its_json_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    nudge.main(
        json_out=True,
        racing_regions_n=1,
        racing_runs=1,
        parking_regions_n=1,
        parking_attempts=2,
        shipped_racing_s=1.0,
        shipped_parking_attempts=1,
        workers=1,
    )
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["bench"] == "nudge"
    regions = line["regions"]
    assert [e["task"] for e in regions] == ["racing", "parking"]
    for e in regions:
        assert KEYS <= set(e)
        assert 0.0 <= e["share_psn"] <= 1.0 and 0.0 <= e["share_blended"] <= 1.0
        assert e["diff_ci95_low"] <= e["share_psn"] - e["share_blended"] <= e["diff_ci95_high"]
    racing, parking = regions
    task = RacingTask()
    assert racing["n_candidates"] == 5
    region = nudge.racing_regions(task.track, 1)[0]
    assert racing["candidates_through"] == len(nudge.laps_through(task, region))
    assert parking["n_candidates"] == N_CANDIDATES
    box = nudge.parking_regions(1)[0]
    assert parking["candidates_through"] == len(nudge.cells_in(box))
    assert line["racing_regions"] == 1 and line["parking_regions"] == 1
    assert line["parking_attempts"] == 1 and line["racing_decisions"] >= 1
