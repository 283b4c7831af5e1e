"""Driving simulation: our vehicle dynamics in a pybullet world, racing and parking tasks."""

from __future__ import annotations

from typing import Any

# The circuits that ship (server/sim/track.py); a protocol names one of these, never a file.
TRACK_NAMES = ("psn_park",)


def make_task(name: str, **options: Any) -> Any:
    """`make_task("racing", track="psn_park" | track_csv=PATH, laps=1, time_limit=180)` or
    `make_task("parking", time_limit=90, ...)` (see ParkingTask). A study builds its task with
    `Protocol.task_kwargs()`; `track_csv` is for offline use only (protocols cannot set it)."""
    if name == "racing":
        from server.sim.racing import RacingTask

        csv_path = options.pop("track_csv", None)
        track = options.pop("track", None)
        if isinstance(track, str):
            from server.sim import track as tracks

            if track not in TRACK_NAMES:
                raise ValueError(f"unknown track {track!r}: expected one of {TRACK_NAMES}")
            options["track"] = getattr(tracks, track)()
        elif track is not None:
            options["track"] = track
        return RacingTask.from_csv(csv_path, **options) if csv_path else RacingTask(**options)
    if name == "parking":
        from server.sim.parking import ParkingTask

        return ParkingTask(**options)
    raise ValueError(f"unknown task {name!r}: expected 'racing' or 'parking'")


def __getattr__(attr: str) -> Any:  # lazy: importing server.sim stays cheap
    if attr in ("Simulation", "StepInfo", "Snapshot", "Rollout"):
        from server.sim import simulation

        return getattr(simulation, attr)
    if attr in ("RacingTask",):
        from server.sim.racing import RacingTask

        return RacingTask
    if attr in ("ParkingTask",):
        from server.sim.parking import ParkingTask

        return ParkingTask
    if attr == "WorldGeometry":
        from server.sim.geometry import WorldGeometry

        return WorldGeometry
    raise AttributeError(attr)
