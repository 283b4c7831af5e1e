"""Recording what the participant's page measured (server/study/client_conditions.py defines
it): the system check with the participant, the client conditions with the trial."""

from __future__ import annotations

import secrets
from typing import Any

from server.storage import repo
from server.storage.models import Participant, Trial, utcnow
from server.study.client_conditions import (
    ClientReport,
    SystemCheckReport,
    SystemCheckSettings,
    evaluate,
    parse,
    reason,
)


class CheckConflict(Exception):
    """The system check cannot be recorded now (another step, already screened out)."""


class TooManyChecks(CheckConflict):
    """The participant has stored as many system checks as a participant may."""


def record_system_check(
    session: Any, p: Participant, settings: SystemCheckSettings, data: Any, most: int = 10
) -> dict[str, Any]:
    """Store the page's system check with participant `p` (a re-run during consent, e.g. after
    a reload, replaces it) and apply the protocol's rule: `exclude` screens the participant
    out (status excluded, the reason recorded, a screen-out code), `allow` flags them. At most
    `most` runs are stored (`runs` counts them; PSNLAB_SYSTEM_CHECKS_MAX): a page that sends
    more is refused (TooManyChecks), so a loop cannot fill the audit log."""
    if not settings.enabled:
        raise CheckConflict("this study has no system check")
    if (p.system_check or {}).get("action") == "excluded" or p.excluded:
        raise CheckConflict("this participation has ended")
    runs = int((p.system_check or {}).get("runs", 1 if p.system_check else 0))
    if runs >= most:
        raise TooManyChecks(f"the system check has run {runs} times: it is not stored again")
    report = parse(SystemCheckReport, data)
    failures = evaluate(settings, report)
    action = "passed" if not failures else "excluded" if settings.below == "exclude" else "allowed"
    stored: dict[str, Any] = {
        "at": utcnow().isoformat(),
        "action": action,
        "passed": not failures,
        "failures": failures,
        "settings": settings.model_dump(),
        "report": report.model_dump(),
        "runs": runs + 1,
    }
    actor = f"participant:{p.id}"
    if action == "excluded":
        stored["screen_out_code"] = "S" + secrets.token_hex(4).upper()
        p.excluded, p.status, p.exclusion_reason = True, "excluded", reason(failures)
        p.finished_at = utcnow()
    p.system_check = stored
    repo.touch(p)
    repo.log_event(
        session,
        actor,
        "system_check.done",
        study_id=p.study_id,
        participant_id=p.id,
        payload=stored,
    )
    if action == "excluded":
        repo.log_event(
            session,
            actor,
            "participant.screened_out",
            study_id=p.study_id,
            participant_id=p.id,
            payload={"reason": p.exclusion_reason, "screen_out_code": stored["screen_out_code"]},
        )
    return stored


def record_client(session: Any, trial: Trial, data: Any) -> dict[str, Any] | None:
    """Store a trial's client conditions; returns them, or None once a complete report is
    stored (a report the page sent as it left arrives after the complete one; a complete
    report is recorded, and audited, once)."""
    report = parse(ClientReport, data)
    old = trial.client or {}
    if old.get("complete"):  # the complete report stands: repeats store nothing, log nothing
        return None
    stored = {**report.model_dump(), "received_at": utcnow().isoformat()}
    trial.client = stored
    if report.complete:  # one audit entry per trial, not one per partial report
        repo.log_event(
            session,
            f"participant:{trial.participant_id}",
            "trial.client_conditions",
            study_id=trial.study_id,
            participant_id=trial.participant_id,
            trial_id=trial.id,
            payload=stored,
        )
    return stored


def participant_view(settings: SystemCheckSettings, p: Participant) -> dict[str, Any]:
    """What the participant page needs to know of the system check."""
    stored = p.system_check or {}
    out: dict[str, Any] = {
        "system_check": settings.model_dump() if settings.enabled else None,
        "system_check_result": None,
    }
    if stored:
        out["system_check_result"] = {
            "action": stored.get("action"),
            "failures": [f["text"] for f in stored.get("failures", [])],
            "screen_out_code": stored.get("screen_out_code"),
        }
    return out
