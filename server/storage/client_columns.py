"""The export's flat columns of what the participant's page measured, stored as JSON by the
study layer (server/study/client_conditions.py defines and checks the reports): a participant's
system check (`SYSTEM_CHECK_TYPES`, `system_check_columns`) and a trial's client conditions
(`CLIENT_TYPES`, `client_columns`), and their meanings (`CLIENT_CODEBOOK`). Plain data, so the
storage layer's export needs nothing of the study layer."""

from __future__ import annotations

from typing import Any

SYSTEM_CHECK_TYPES: dict[str, str] = {
    "syscheck_action": "string",
    "syscheck_passed": "boolean",
    "syscheck_failures": "string",
    "syscheck_webgl": "boolean",
    "syscheck_renderer": "string",
    "syscheck_fps_median": "float64",
    "syscheck_fps_p5": "float64",
    "syscheck_rtt_ms": "float64",
    "syscheck_window_w": "Int64",
    "syscheck_window_h": "Int64",
    "syscheck_gamepads": "string",
    "syscheck_screen_out_code": "string",
}
CLIENT_FIELDS = (
    "complete",
    "page_loads",
    "fps_median",
    "fps_p5",
    "fps_source",
    "latency_ms_median",
    "latency_ms_p95",
    "latency_n",
    "latency_source",
    "controls_sent",
    "controls_unsent",
    "controls_dropped",
    "focus_losses",
    "visibility_losses",
    "window_w",
    "window_h",
    "dpr",
    "user_agent",
)
_CLIENT_KINDS = {
    "complete": "boolean",
    "fps_median": "float64",
    "fps_p5": "float64",
    "latency_ms_median": "float64",
    "latency_ms_p95": "float64",
    "dpr": "float64",
    "fps_source": "string",
    "latency_source": "string",
    "user_agent": "string",
}
CLIENT_TYPES: dict[str, str] = {f"client_{f}": _CLIENT_KINDS.get(f, "Int64") for f in CLIENT_FIELDS}

CLIENT_CODEBOOK: dict[str, str] = {
    "client_*": "the participant's page, measured during the trial (web/static/js/"
    "client-conditions.js); NA when the page sent nothing (an API client or a bot, "
    "or a page that never reported).",
    "client_complete": "the page saw the trial's end; false: it left (reload, closed tab) and "
    "these are the measurements sent as it left or on its next load.",
    "client_page_loads": "pages that measured this trial (more than 1 after a reload; the "
    "counts add up over them).",
    "client_fps_median, client_fps_p5": "frames per second of the 3D view while the trial was "
    "shown: the median and the 5th percentile of 1/frame "
    "interval (animation frames of the view's document; "
    "intervals over 1 s, e.g. a hidden tab, left out).",
    "client_fps_source": "view: frames of the view's own document; page: of the participant "
    "page (no view, or the view's document unreachable).",
    "client_latency_ms_median, client_latency_ms_p95": "input-to-pose latency, ms: from the "
    "page sending a changed control (seq s) to the view receiving the first pose computed "
    "with a control >= s (`latency_source` pose), or without a view the first status "
    "message (status). Measured only while driving; includes one server tick.",
    "client_latency_n": "latency measurements (one per control change that was answered).",
    "client_controls_sent": "control messages the page sent while the trial was live.",
    "client_controls_unsent": "control ticks the page could not send (its connection was "
    "down while driving).",
    "client_controls_dropped": "control messages the server refused (over its rate limit, or "
    "invalid), as it reported them to the page.",
    "client_focus_losses, client_visibility_losses": "times the window lost focus / the tab "
    "was hidden during the trial.",
    "client_window_w, client_window_h, client_dpr": "the window's size in CSS pixels and its "
    "device-pixel ratio at the report.",
    "client_user_agent": "the browser's user agent string.",
    "syscheck_*": "participants: the system check before consent (server/study/"
    "client_conditions.py). action passed | allowed (below a threshold, "
    "continued, flagged) | excluded (screened out with syscheck_screen_out_code); "
    "failures: the thresholds missed; NA: no check recorded (API clients, bots).",
}


def system_check_columns(stored: dict[str, Any] | None) -> dict[str, Any]:
    """A participant's stored system check as SYSTEM_CHECK_TYPES columns."""
    if not stored:
        return {}
    r = stored.get("report") or {}
    return {
        "syscheck_action": stored.get("action"),
        "syscheck_passed": stored.get("passed"),
        "syscheck_failures": "; ".join(f.get("check", "") for f in stored.get("failures", []))
        or None,
        "syscheck_webgl": r.get("webgl"),
        "syscheck_renderer": r.get("renderer"),
        "syscheck_fps_median": r.get("fps_median"),
        "syscheck_fps_p5": r.get("fps_p5"),
        "syscheck_rtt_ms": r.get("rtt_ms"),
        "syscheck_window_w": r.get("window_w"),
        "syscheck_window_h": r.get("window_h"),
        "syscheck_gamepads": "; ".join(r.get("gamepads") or []) or None,
        "syscheck_screen_out_code": stored.get("screen_out_code"),
    }


def client_columns(stored: dict[str, Any] | None) -> dict[str, Any]:
    """A trial's stored client conditions as CLIENT_TYPES columns."""
    if not stored:
        return {}
    return {f"client_{f}": stored.get(f) for f in CLIENT_FIELDS}
