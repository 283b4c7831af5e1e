"""A recorded racing calibration study written straight into a database: participants who
each drove assisted (`blended`) and unassisted (`none`) trials along +x at 20 m/s, crashing now
and then between x = 150 and 250 m when unassisted, so that assistance pays off just before
that stretch."""

from __future__ import annotations

from pathlib import Path

from server.storage import db, repo
from server.storage.models import SAMPLE_COLUMNS, Trial
from server.storage.samples import write_rows
from server.study import estimators
from server.study.protocol import load_protocol

ROOT = Path(__file__).resolve().parents[2]
MODES = ("blended", "none", "blended", "none")


def sample_rows(trial_id: int, assisted: bool, n: int = 900, jitter: float = 0.0) -> list[tuple]:
    rows = []
    for k in range(n):
        x = 20.0 * k / 60.0 + jitter
        crash = (not assisted) and 150 <= x <= 250 and k % 30 == 0
        vals: dict[str, object] = dict.fromkeys(SAMPLE_COLUMNS, 0.0)
        vals.update(
            trial_id=trial_id,
            tick=k,
            t=k / 60.0,
            x=x,
            y=0.0,
            vx=20.0,
            alpha=0.8 if assisted else 0.0,
            phi_zpd=None,
            collision=crash,
            candidate=None,
            goal_x=None,
            goal_y=None,
        )
        rows.append(tuple(vals[c] for c in SAMPLE_COLUMNS))
    return rows


def make_calibration(
    url: str, people: int = 3, modes: tuple[str, ...] = MODES, name: str | None = None
) -> int:
    """A calibration study (study_protocols/zpd_calibration.yaml) on `url` whose `people`
    participants each completed `modes`; returns its id."""
    model, text = load_protocol(ROOT / "study_protocols" / "zpd_calibration.yaml")
    ids = []
    with db.session_scope(url) as s:
        study = estimators.create_study(s, model, text, name=name, seed=1)
        for i, p in enumerate(repo.create_participants(s, study, people)):
            for k, mode in enumerate(modes):
                t = Trial(
                    participant_id=p.id,
                    study_id=study.id,
                    task="racing",
                    phase="calibration",
                    phase_index=k,
                    seq=k,
                    assistance=mode,
                    status="completed",
                    metrics={},
                )
                s.add(t)
                s.flush()
                ids.append((t.id, mode != "none", 0.5 * i))
        sid = study.id
    eng = db.engine_for(url)
    for tid, assisted, jitter in ids:
        write_rows(eng, sample_rows(tid, assisted, jitter=jitter))
    return sid
