"""phi_zpd refitted for each PSN participant during a study (Algorithm 1's UpdateZPD; the
paper's Section 4 refits every 30 episodes, and names refitting to a human learner as the next
step).

A protocol with `zpd_refit: {every_trials: N}` asks for it: once N more of a PSN
participant's trials have completed since their estimator was last fitted, it is refitted
from their completed assisted and unassisted trials so far (the last `window_trials` if the
protocol says so), on top of the study's frozen estimator as the prior
(`ZPDEstimator.posterior`: the prior counts as `prior_weight` of the participant's own data
points, so that a participant with little data stays near it). Each refit is a new artifact
(its provenance: the prior's hash, the participant, the trials) and becomes the participant's
(`participants.estimator_sha256`), so that their next trials record it, on any host.

The refit runs on one thread of the app beside the trials, after the trial's end is written;
the next trial's start waits for a refit in flight at most `START_WAIT_S`, then starts on the
estimator in effect. A refit that fails keeps the previous estimator, and the audit log
(`zpd.refit_failed`) and the dashboards say why."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from sqlalchemy import select

from server.assist import train, zpd
from server.storage import db, repo
from server.storage.models import Participant, Study, Trial
from server.study import estimators

log = logging.getLogger(__name__)

START_WAIT_S = 1.0
CLOSE_WAIT_S = 5.0  # a refit in flight at shutdown is written, not lost


def due(session: Any, participant: Participant) -> list[Trial] | None:
    """The participant's completed trials if a refit is due now, else None."""
    study = session.get_one(Study, participant.study_id)
    rule = repo.study_protocol(study).zpd_refit
    if rule is None or participant.condition != "psn":
        return None
    done = list(
        session.scalars(
            select(Trial)
            .where(
                Trial.participant_id == participant.id,
                Trial.status == "completed",
                Trial.excluded.is_(False),
            )
            .order_by(Trial.id)
        )
    )
    last = 0  # trials behind the participant's estimator in effect
    if participant.estimator_sha256 is not None:
        art = repo.zpd_artifact(session, participant.estimator_sha256)
        last = len((art.provenance or {}).get("trials", [])) if art is not None else 0
    # a refit not made when due (an end held in an outage) is made at the next end
    return done if len(done) - last >= rule.every_trials else None


def refit(url: str, participant_id: int) -> dict[str, Any] | None:
    """Refit one participant's estimator if it is due; returns what was stored (None: not
    due). Raises what made it fail; nothing is changed then."""
    with db.session_scope(url) as session:
        p = session.get_one(Participant, participant_id)
        trials = due(session, p)
        if trials is None:
            return None
        study = session.get_one(Study, p.study_id)
        protocol = repo.study_protocol(study)
        assert protocol.zpd_refit is not None  # due() checked
        prior_ref = estimators.frozen_for(session, study)["psn"]
        prior = zpd.from_dict(estimators.CACHE.get(session, prior_ref["sha256"]).params)
        window = protocol.zpd_refit.window_trials
        used = trials[-window:] if window else trials
        tf = train.trials_frame(used)
        samples = repo.samples_frame(session, [t.id for t in used])
        weight = protocol.zpd_refit.weight_for(protocol.task)
        est, counts = train.refit_from_frames(
            prior, protocol.task, tf, samples, protocol.failure_penalty_s(), weight
        )
        provenance = {
            "source": "refit",
            "prior_sha256": prior_ref["sha256"],
            "prior_version": prior_ref["version"],
            "prior_weight": weight,
            "participant_id": p.id,
            "trials": [t.id for t in trials],  # every completed trial when it was made
            "fitted_on": [t.id for t in used],
            **counts,
            "code_version": train.code_version(),
        }
        art = estimators.store(
            session,
            protocol.task,
            est,
            provenance,
            study_id=study.id,
            participant_id=p.id,
            actor="system",
        )
        p.estimator_sha256 = art.sha256
        out = {"sha256": art.sha256, "version": art.version, "trials": len(trials)}
        repo.log_event(
            session, "system", "zpd.refitted", study_id=study.id, participant_id=p.id, payload=out
        )
        return out


def record_failure(
    url: str,
    notify: Callable[[dict[str, Any]], None],
    participant_id: int,
    action: str,
    why: str,
    extra: Callable[[Participant], dict[str, Any]] | None = None,
) -> None:
    """Something the experimenter must know failed for a participant (a refit, a trial's
    start): the audit log gets `action` with the reason (and `extra(participant)`), and the
    dashboards a message of type `action` with dots as underscores, e.g. zpd_refit_failed."""
    try:
        with db.session_scope(url) as session:
            p = session.get_one(Participant, participant_id)
            payload = {"reason": why, **(extra(p) if extra else {})}
            repo.log_event(
                session,
                "system",
                action,
                study_id=p.study_id,
                participant_id=participant_id,
                payload=payload,
            )
    except Exception:
        log.exception("%s of participant %s could not be recorded", action, participant_id)
    notify({"type": action.replace(".", "_"), "participant_id": participant_id, "reason": why})


class Refits:
    """The app's refits: one thread, at most one refit in flight per participant."""

    def __init__(self, url: str, notify: Callable[[dict[str, Any]], None]) -> None:
        self.url, self._notify = url, notify
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="zpd-refit")
        self._running: dict[int, threading.Event] = {}
        self._lock = threading.Lock()

    def after_end(self, participant_id: int) -> None:
        """A trial of theirs ended and was written: refit if it is due (off this thread)."""
        with self._lock:
            if participant_id in self._running:
                return  # the one in flight reads every trial written before it
            done = self._running[participant_id] = threading.Event()
        try:
            self._pool.submit(self._run, participant_id, done)
        except RuntimeError:  # shutting down
            with self._lock:
                self._running.pop(participant_id, None)

    def _run(self, participant_id: int, done: threading.Event) -> None:
        try:
            out = refit(self.url, participant_id)
            if out is not None:
                self._notify({"type": "zpd_refit", "participant_id": participant_id, **out})
        except Exception as exc:
            log.exception("phi_zpd refit of participant %s failed", participant_id)
            self._failed(participant_id, f"{type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                self._running.pop(participant_id, None)
            done.set()

    def _failed(self, participant_id: int, why: str) -> None:
        record_failure(
            self.url,
            self._notify,
            participant_id,
            "zpd.refit_failed",
            why,
            lambda p: {"kept": p.estimator_sha256 or "the study's"},
        )

    def wait(self, participant_id: int, timeout: float = START_WAIT_S) -> bool:
        """Wait for a refit of theirs in flight, at most `timeout`; True if none is left."""
        with self._lock:
            done = self._running.get(participant_id)
        return done is None or done.wait(timeout)

    def close(self, timeout: float = CLOSE_WAIT_S) -> None:
        """Stop taking refits; those already asked for are finished (a second or so each),
        for at most `timeout` in all."""
        with self._lock:
            pending = list(self._running.values())
        self._pool.shutdown(wait=False)
        deadline = time.monotonic() + timeout
        for done in pending:
            done.wait(max(deadline - time.monotonic(), 0.0))
