"""App hosts sharing one database: each holds a lease in `app_hosts`, renewed by a heartbeat;
a running trial whose host holds no live lease is an orphan (its host died or was cut off)
and any host interrupts it, so its participant can resume on another host.

One host (the embedded SQLite default) is the same with nobody else to watch. The host's name
(`Settings.app_host_name`) is written on every trial it starts and on the participants it
serves; its start-up sweep interrupts only its own trials (and those of no host, written
before hosts were named)."""

from __future__ import annotations

import datetime as dt
import logging
import os
import secrets
import threading

from sqlalchemy import delete, or_, select, update
from sqlalchemy.orm import Session

from server import __version__
from server.storage import db, repo
from server.storage.models import AppHost, Trial, utcnow
from server.study import engine

log = logging.getLogger(__name__)

HOST_LOST = "host_lost"  # end_reason of a trial whose host's lease expired

# The proxy (deploy/nginx/) sends every request about one participant to one host by a
# consistent hash of a routing key: the first ROUTE_KEY_LEN characters of their link code,
# found in the path (/p/{code}, /api/p/{code}/…, /ws/p/{code}, and view tokens that start
# with it) or, for the dashboard's calls about a participant, in the `route` query parameter.
# A prefix, not the code: a view URL must not give away the link (48 of its 192 bits).
ROUTE_KEY_LEN = 8


def route_key(code: str) -> str:
    return code[:ROUTE_KEY_LEN]


def routed_token(code: str) -> str:
    """A secret token whose URLs the proxy routes to the host of participant `code`."""
    return f"{route_key(code)}.{secrets.token_urlsafe(24)}"


class RunningElsewhere(RuntimeError):
    """The participant's trial runs on another host that is alive: ask again later (by then
    the proxy sends them back there, or its lease has expired)."""

    def __init__(self, host: str, retry_after: int) -> None:
        super().__init__(
            f"your session is still open on another server ({host}); retrying in {retry_after} s"
        )
        self.host, self.retry_after = host, retry_after


def live_hosts(session: Session, now: dt.datetime | None = None) -> set[str]:
    """The names of the hosts whose lease has not expired."""
    now = now or utcnow()
    return set(session.scalars(select(AppHost.name).where(AppHost.lease_until >= now)))


def sweep_own(session: Session, name: str) -> int:
    """At start-up: this host's running trials (and any of no host) were cut by its stop."""
    stmt = select(Trial).where(
        Trial.status == "running", or_(Trial.host == name, Trial.host.is_(None))
    )
    return sum(_interrupt(session, t, "server_restart") for t in session.scalars(stmt).all())


def reap_orphans(session: Session, name: str, now: dt.datetime | None = None) -> int:
    """Interrupt the running trials of hosts without a live lease (never this host's own);
    forget hosts whose lease expired."""
    now = now or utcnow()
    alive = live_hosts(session, now) | {name}
    stmt = select(Trial).where(Trial.status == "running", Trial.host.is_not(None))
    n = sum(
        _interrupt(session, t, HOST_LOST, name)
        for t in session.scalars(stmt).all()
        if t.host not in alive
    )
    session.execute(delete(AppHost).where(AppHost.lease_until < now, AppHost.name != name))
    return n


def claim(session: Session, participant_id: int, name: str, lease_s: float) -> None:
    """Before host `name` starts a participant's trial (superseding any running one): a trial
    of theirs running on another host that is alive raises RunningElsewhere; one on a host
    that is dead is interrupted as lost."""
    stmt = select(Trial).where(
        Trial.participant_id == participant_id,
        Trial.status == "running",
        Trial.host.is_not(None),
        Trial.host != name,
    )
    now = utcnow()
    for trial in session.scalars(stmt).all():
        assert trial.host is not None  # the query's is_not(None)
        row = session.get(AppHost, trial.host)
        if row is not None and _aware(row.lease_until) >= now:
            left = (_aware(row.lease_until) - now).total_seconds()
            raise RunningElsewhere(trial.host, max(1, min(int(left) + 1, int(lease_s) + 1)))
        _interrupt(session, trial, HOST_LOST, name)


def _interrupt(session: Session, trial: Trial, reason: str, by: str | None = None) -> bool:
    """End a running trial `interrupted` (once: `engine.finish_trial`), keeping its metrics;
    `by`: the host that found another host's trial lost (else the system's own sweep)."""
    actor = f"host:{by}" if by else "system"
    return engine.finish_trial(
        session, trial.id, "interrupted", reason, trial.metrics or {}, actor_name=actor
    )


def _aware(t: dt.datetime) -> dt.datetime:
    return t if t.tzinfo is not None else t.replace(tzinfo=dt.UTC)  # SQLite drops the zone


class HostLease:
    """This host's lease: registered at start, renewed every `lease_s / 3`, given up at a
    clean stop. Each renewal also reaps the orphans of dead hosts. An outage only delays
    both (the lease may then expire: the others take the host's trials for lost, and its
    late end writes change nothing — `engine.finish_trial` ends a trial once)."""

    def __init__(self, url: str, name: str, lease_s: float) -> None:
        self.url, self.name, self.lease_s = url, name, lease_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.reaped = 0

    def start(self) -> int:
        """Register (replacing a row of this name left by a crash), sweep this host's own
        trials, reap orphans; then keep renewing in a thread. Returns the trials swept."""
        with db.session_scope(self.url) as session:
            session.execute(delete(AppHost).where(AppHost.name == self.name))
            now = utcnow()
            session.add(self._row(now))
            swept = sweep_own(session, self.name)
        self.renew()
        self._thread = threading.Thread(target=self._loop, name="host-lease", daemon=True)
        self._thread.start()
        return swept

    def renew(self) -> None:
        with db.session_scope(self.url) as session:
            now = utcnow()
            matched = repo.rows_matched(
                session,
                update(AppHost)
                .where(AppHost.name == self.name)
                .values(heartbeat_at=now, lease_until=self._until(now)),
            )
            if matched == 0:  # our lease expired (an outage) and another host removed it
                log.warning(
                    "host lease lost and taken again", extra={"fields": {"host": self.name}}
                )
                session.add(self._row(now))
            n = reap_orphans(session, self.name, now)
        if n:
            self.reaped += n
            log.warning(
                "trials of a lost host interrupted",
                extra={"fields": {"host": self.name, "trials": n}},
            )

    def stop(self) -> None:
        """A clean stop: the lease is given up (this host's trials were ended first)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        try:
            with db.session_scope(self.url) as session:
                session.execute(delete(AppHost).where(AppHost.name == self.name))
        except Exception as exc:  # the lease then expires by itself
            log.warning("host lease not given up: %s", db.reason(exc))

    def _row(self, now: dt.datetime) -> AppHost:
        return AppHost(
            name=self.name,
            started_at=now,
            heartbeat_at=now,
            lease_until=self._until(now),
            pid=os.getpid(),
            version=__version__,
        )

    def _until(self, now: dt.datetime) -> dt.datetime:
        return now + dt.timedelta(seconds=self.lease_s)

    def _loop(self) -> None:
        while not self._stop.wait(self.lease_s / 3):
            try:
                self.renew()
            except Exception as exc:
                log.warning(
                    "host lease not renewed: %s", db.reason(exc) if db.unavailable(exc) else exc
                )
