"""The worker bound and releases, on the real Live with in-process hosts (fast): at the bound a
start ends the longest-idle worker to make room (warming never does), and a participant who
is excluded or deleted loses their worker."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from server.config import Settings, get_settings
from server.storage import db, repo
from server.storage.models import Participant
from server.study.live import Live, WorkersBusy
from server.study.plan import steps
from server.study.protocol import parse_protocol
from tests.support.waiting import wait_until

PROTOCOL = """
name: Worker pool test
task: racing
conditions: [none]
texts: {consent: c, instructions: i}
phases: [{name: baseline, trials: 2, assistance: none}]
trial: {time_limit_s: 30, countdown_s: 0}
"""


@pytest.fixture
def pool(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Live, list[int]]]:
    monkeypatch.setenv("DATABASE_URL", sqlite_url)
    get_settings.cache_clear()
    proto = parse_protocol(PROTOCOL)
    with db.session_scope(sqlite_url) as s:
        study = repo.create_study(s, proto, PROTOCOL, seed=1)
        people = repo.create_participants(s, study, 3)
        for p in people:
            p.status, p.current_step = "active", steps(proto).index("trial:0")
        pids = [p.id for p in people]
    live = Live(
        Settings(database_url=sqlite_url, process_per_participant=False, max_workers=1),
        with_view=False,
    )
    with db.session_scope(sqlite_url) as s:
        for pid in pids:
            live.session(s.get(Participant, pid), proto.task, proto.task_kwargs())
    yield live, pids
    live.shutdown()
    get_settings.cache_clear()


def test_at_the_bound_an_idle_worker_makes_room_and_a_running_one_does_not(pool) -> None:
    live, (a, b, c) = pool
    sa, sb, sc = (live.sessions[p] for p in (a, b, c))
    live.ensure_view(sa)  # A is warmed and idle
    assert live.worker_counts() == {"workers": 1, "max_workers": 1}
    live.warm(sb)  # a guess never takes another's worker
    wait_until(lambda: not sb.warming, 30)
    assert sb.host is None and sa.host is not None
    live.start_trial(b)  # a start does: A's idle worker ends
    assert sa.host is None and sb.trial_host is not None
    assert live.worker_counts()["workers"] == 1
    with pytest.raises(WorkersBusy) as busy:  # B's trial runs: nothing to end for C
        live.start_trial(c)
    assert busy.value.retry_after > 0 and "your place is kept" in str(busy.value)
    assert sc.host is None and sb.trial_host is not None
    live.abort(b)


def test_an_excluded_or_deleted_participant_loses_the_worker(pool, sqlite_url: str) -> None:
    live, (a, b, _) = pool
    sa = live.sessions[a]
    live.ensure_view(sa)
    with db.session_scope(sqlite_url) as s:
        p = s.get(Participant, a)
        p.excluded, p.status = True, "excluded"
    live.broadcast({"type": "participant", "participant_id": a})  # as the admin API does
    wait_until(lambda: sa.host is None, 30)
    assert live.worker_counts()["workers"] == 0

    sb = live.sessions[b]
    live.ensure_view(sb)
    with db.session_scope(sqlite_url) as s:
        s.delete(s.get(Participant, b))
    live.broadcast({"type": "deleted", "participant_id": b, "study_id": 1})
    wait_until(lambda: b not in live.sessions, 30)
    assert sb.host is None and live.worker_counts()["workers"] == 0
