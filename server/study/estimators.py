"""phi_zpd estimators as study data: stored, named by a protocol, frozen into its study, loaded
for each trial, recorded on it.

An estimator is a row of `zpd_artifacts`, identified by its task, its version and the SHA-256
of its canonical content (`zpd.content_sha256`), with its provenance and quality report. The
estimator shipped with the code for each task is imported once, as version 0 with provenance
"shipped" (`ensure_shipped`): from then on the database, which every app host shares, is the
only place a trial's phi comes from.

A protocol names the estimator of each assisted mode in `assist.<mode>.estimator`: `default`
(the shipped version 0), a version number (`"1"`) or a hash prefix (at least 8 hex digits).
Every study freezes blended's and PSN's; one that runs `blended_matched` freezes its too (its
phi is only recorded, as blended's is: `frozen_modes`).
`create_study` resolves these names before anything is written and refuses, with
`EstimatorError`, one that does not exist or was fitted on another task or feature set; the
study freezes the resolved hashes (`studies.estimators`). At a trial's start `for_trial` picks
the participant's refitted estimator (server/study/refit.py) or the study's frozen one, loads
its content from the database (cached by hash, checked against it) and the trial records it.
Unassisted trials record phi_zpd too, with the PSN mode's estimator."""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.assist import zpd
from server.storage import repo
from server.storage.models import Participant, Study, ZpdArtifact
from server.study.protocol import Protocol

log = logging.getLogger(__name__)

MODES = ("blended", "psn")  # the modes whose AssistParams name an estimator in every study
# ... and in a study that runs it: blended_matched reports phi as blended does (module doc)
OPTIONAL_MODES = ("blended_matched",)
MIN_PREFIX = 8


class EstimatorError(ValueError):
    """A protocol names an estimator that cannot be used: the message names it and lists the
    stored ones of its task."""


class EstimatorUnavailable(RuntimeError):
    """A trial's estimator cannot be loaded (missing or corrupt row): its start fails."""


@dataclass(frozen=True)
class TrialEstimator:
    """The estimator one trial runs with: its identity and its content (`to_dict()`)."""

    sha256: str
    version: int
    params: dict[str, Any]


def expected_features(protocol: Protocol) -> str:
    """The feature set an estimator must have been fitted on to serve this protocol's task."""
    if protocol.task == "racing":
        return f"linear:{protocol.task_options.get('track', 'psn_park')}"
    return "table:x,y"


def store(
    session: Session,
    task: str,
    est: zpd.ZPDEstimator,
    provenance: dict[str, Any],
    *,
    report: dict[str, Any] | None = None,
    study_id: int | None = None,
    participant_id: int | None = None,
    version: int | None = None,
    actor: str = "system",
) -> ZpdArtifact:
    """Store a fitted estimator (the next version of its task unless `version` is given)."""
    params = est.to_dict()
    return repo.save_zpd_artifact(
        session,
        task,
        est.kind,
        params,
        provenance,
        sha256=zpd.content_sha256(params),
        features=zpd.feature_set(params),
        report=report,
        study_id=study_id,
        participant_id=participant_id,
        version=version,
        actor=actor,
    )


def ensure_shipped(session: Session) -> None:
    """Import each task's shipped estimator as its version 0 if the database has none. Two
    hosts doing it at once: one insert wins, the other finds its row."""
    for task in ("racing", "parking"):
        if repo.load_zpd_artifact(session, task, version=0) is not None:
            continue
        try:
            data = zpd.shipped(task)
        except FileNotFoundError:
            continue
        est = zpd.from_dict(data["estimator"])
        provenance = {**data.get("provenance", {}), "source": "shipped"}
        try:
            with session.begin_nested():
                store(session, task, est, provenance, version=0, actor="system")
        except IntegrityError:
            pass  # another host imported it first


def _listing(session: Session, task: str) -> str:
    rows = repo.zpd_artifacts(session, task)
    if not rows:
        return f"no {task} estimator is stored (train one: psnlab zpd train)"
    return f"stored {task} estimators: " + "; ".join(
        f"version {a.version} ({a.sha256[:12]}, {a.features})" for a in rows
    )


def resolve(session: Session, task: str, ref: str, features: str | None) -> ZpdArtifact:
    """The stored estimator a protocol's `estimator` names (module docstring); `features`
    None: of any feature set."""
    ensure_shipped(session)
    name = str(ref).strip()
    art: ZpdArtifact | None = None
    if name == "default":
        art = repo.load_zpd_artifact(session, task, version=0)
    elif name.isdigit():
        art = repo.load_zpd_artifact(session, task, version=int(name))
    elif len(name) >= MIN_PREFIX and all(c in "0123456789abcdef" for c in name.lower()):
        found = [a for a in repo.zpd_artifacts(session) if a.sha256.startswith(name.lower())]
        if len(found) > 1:
            raise EstimatorError(f"estimator {name!r} matches {len(found)} stored hashes")
        art = found[0] if found else None
    else:
        raise EstimatorError(
            f"estimator {name!r} is not 'default', a version number or a hash prefix of at "
            f"least {MIN_PREFIX} hex digits"
        )
    if art is None:
        raise EstimatorError(f"no {task} estimator {name!r}; {_listing(session, task)}")
    if art.task != task:
        raise EstimatorError(
            f"estimator {name!r} ({art.sha256[:12]}) was trained for {art.task}, not {task}"
        )
    if features is not None and art.features != features:
        raise EstimatorError(
            f"estimator {name!r} (version {art.version}, {art.sha256[:12]}) has the feature "
            f"set {art.features}; this protocol's task needs {features}"
        )
    return art


def frozen_modes(protocol: Protocol) -> tuple[str, ...]:
    """The modes whose estimators a study of `protocol` freezes: blended and psn always (an
    older study's dict has just these), blended_matched when a trial can run it."""
    used = protocol.modes()
    return MODES + tuple(m for m in OPTIONAL_MODES if m in used)


def freeze(session: Session, protocol: Protocol) -> dict[str, dict[str, Any]]:
    """{mode: {sha256, version}} of the estimators the protocol names, resolved now."""
    features = expected_features(protocol)
    out: dict[str, dict[str, Any]] = {}
    for mode in frozen_modes(protocol):
        ref = getattr(protocol.assist, mode).estimator
        try:
            art = resolve(session, protocol.task, ref, features)
        except EstimatorError as exc:
            raise EstimatorError(f"assist.{mode}.estimator: {exc}") from None
        out[mode] = {"sha256": art.sha256, "version": art.version}
    return out


def create_study(
    session: Session,
    protocol: Protocol,
    protocol_yaml: str,
    name: str | None = None,
    seed: int | None = None,
    actor: str = "system",
    estimator: str | None = None,
) -> Study:
    """A study with its estimators resolved and frozen; EstimatorError before anything is
    written when the protocol names one that cannot serve it. `estimator` (the dashboard's
    choice) replaces every frozen mode's `estimator` of the protocol; the frozen protocol says
    so."""
    if estimator is not None:
        assist = protocol.assist.model_copy(
            update={
                m: dataclasses.replace(getattr(protocol.assist, m), estimator=estimator)
                for m in frozen_modes(protocol)
            }
        )
        protocol = protocol.model_copy(update={"assist": assist})
    frozen = freeze(session, protocol)
    study = repo.create_study(session, protocol, protocol_yaml, name=name, seed=seed, actor=actor)
    study.estimators = frozen
    repo.log_event(
        session,
        actor,
        "study.estimators_frozen",
        study_id=study.id,
        payload={**frozen, "chosen": estimator} if estimator else frozen,
    )
    return study


class ArtifactCache:
    """Estimators' contents by hash, checked against it when read; a few kept (LRU)."""

    def __init__(self, size: int = 16) -> None:
        self._items: OrderedDict[str, TrialEstimator] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, session: Session, sha256: str) -> TrialEstimator:
        with self._lock:
            if sha256 in self._items:
                self._items.move_to_end(sha256)
                return self._items[sha256]
        art = repo.zpd_artifact(session, sha256)
        if art is None:
            raise EstimatorUnavailable(f"phi_zpd estimator {sha256[:12]} is not in the database")
        params = art.params
        if not isinstance(params, dict) or zpd.content_sha256(params) != sha256:
            raise EstimatorUnavailable(
                f"phi_zpd estimator version {art.version} ({sha256[:12]}) is corrupt: its "
                "content no longer matches its hash"
            )
        item = TrialEstimator(sha256=sha256, version=art.version, params=params)
        with self._lock:
            self._items[sha256] = item
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return item


CACHE = ArtifactCache()


def frozen_for(session: Session, study: Study) -> dict[str, dict[str, Any]]:
    """The study's frozen estimators; a study made before they were frozen is frozen now,
    from its protocol, once."""
    if not study.estimators:
        study.estimators = freeze(session, repo.study_protocol(study))
        repo.log_event(
            session,
            "system",
            "study.estimators_frozen",
            study_id=study.id,
            payload=study.estimators,
        )
    return study.estimators


def for_trial(
    session: Session, study: Study, participant: Participant, mode: str
) -> TrialEstimator:
    """The estimator a trial of `participant` under `mode` runs with (module docstring)."""
    frozen = frozen_for(session, study)
    ref = frozen.get(mode if mode in MODES + OPTIONAL_MODES else "psn") or frozen["psn"]
    return CACHE.get(session, participant.estimator_sha256 or ref["sha256"])


def describe(art: ZpdArtifact) -> dict[str, Any]:
    """An artifact as the dashboard and `psnlab zpd list` show it (content left out)."""
    return {
        "task": art.task,
        "version": art.version,
        "sha256": art.sha256,
        "kind": art.kind,
        "features": art.features,
        "source": (art.provenance or {}).get("source", "trained"),
        "study_id": art.study_id,
        "participant_id": art.participant_id,
        "created_at": art.created_at.isoformat() if art.created_at else None,
        "provenance": art.provenance,
        "report": art.report,
    }


def train_from_study(
    session: Session,
    study_id: int,
    task: str,
    include_psn: bool = False,
    actor: str = "cli",
    norm: str = "affine",
) -> ZpdArtifact:
    """Fit on a study's completed calibration trials and store the next version with its
    quality report; `train.TooLittleData` (nothing stored) when they cannot fit it."""
    from server.assist import train

    if task not in ("racing", "parking"):
        raise ValueError(f"unknown task {task!r}: use racing or parking")
    study = session.get(Study, study_id)
    if study is None:
        raise ValueError(f"no study {study_id}")
    trials = repo.calibration_trials(session, study_id, task)
    tf = train.trials_frame(trials)
    samples = repo.samples_frame(session, [t.id for t in trials])
    protocol = repo.study_protocol(study)
    est, provenance, report = train.train_from_frames(
        task, tf, samples, protocol.failure_penalty_s(), include_psn=include_psn, norm=norm
    )
    provenance = {**provenance, "study_id": study_id, "study_name": study.name}
    return store(session, task, est, provenance, report=report, study_id=study_id, actor=actor)
