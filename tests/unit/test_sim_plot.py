"""`psnlab plot track` / `psnlab plot parking` write PNGs."""

from __future__ import annotations

from pathlib import Path

from server.sim.plot import plot_parking, plot_track


def test_plots_write_pngs(artifacts: Path) -> None:
    for fn, name in ((plot_track, "sim_track.png"), (plot_parking, "sim_parking.png")):
        out = fn(artifacts / name)
        data = out.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(data) > 20_000
