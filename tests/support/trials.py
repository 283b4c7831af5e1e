"""A study with one participant and one running trial, for tests that write samples."""

from __future__ import annotations

from server.storage import db, repo
from server.storage.models import Trial
from server.study.protocol import load_protocol


def study_with_trial(url: str, seed: int = 7) -> int:
    """The id of a running baseline trial of a new racing study's only participant."""
    model, text = load_protocol("study_protocols/racing.yaml")
    with db.session_scope(url) as s:
        study = repo.create_study(s, model, text, seed=seed)
        p = repo.create_participants(s, study, 1)[0]
        t = Trial(
            participant_id=p.id,
            study_id=study.id,
            task="racing",
            phase="baseline",
            phase_index=0,
            seq=0,
            assistance="none",
            status="running",
        )
        s.add(t)
        s.flush()
        return t.id
