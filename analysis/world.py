"""The tasks' static worlds for the figures, from the simulation package (server/sim): the
racing circuit and the parking street. Absent parts give None, and the figures then show only
where the logged cars drove."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np


@lru_cache
def racing_track() -> Any | None:
    """The circuit (`server.sim.track.Track`) the racing task drives, or None."""
    try:
        from server.sim.track import psn_park
    except ImportError:
        return None
    return psn_park()


def outline(task: str) -> list[np.ndarray] | None:
    """Polylines (N, 2) to draw under the data: track edges, or the parking street's boxes."""
    if task == "racing":
        track = racing_track()
        if track is None:
            return None
        left, right = track.edges()
        return [np.vstack((left, left[:1])), np.vstack((right, right[:1]))]
    try:
        from server.sim import make_task

        geometry = make_task(task).geometry()
    except (ImportError, AttributeError, TypeError, ValueError):
        return None
    lines = [np.vstack((b.corners(), b.corners()[:1])) for b in geometry.boxes]
    if geometry.target is not None:
        c = geometry.target.corners()
        lines.append(np.vstack((c, c[:1])))
    return lines
