"""What the participant's machine can do and did: the system check before consent ends, and the
client conditions of each trial, both measured in the participant's page.

- `SystemCheckSettings` (the protocol's `system_check:` section): thresholds and what happens
  below them (`exclude`: screened out with a screen-out code; `allow`: continues, flagged).
- `SystemCheckReport`: what the page measured (WebGL, a render test's frame rate, the
  WebSocket round trip, the window, gamepads); `evaluate` compares it with the thresholds.
- `ClientReport`: a trial's client conditions (view frame rate, input-to-pose latency, control
  messages not delivered, focus and visibility losses, window, user agent), sent by the page
  at the trial's end (or, after a reload, what it had measured so far).
- `ExcludeTrialsIf` (the protocol's `exclude_trials_if:`): criteria on those conditions that
  the analysis (analysis/client.py) applies as trial exclusions.
- Their flat export columns and codebook: server/storage/client_columns.py.

Bounds are generous but finite: a value outside them is a broken or hostile page, refused with
a message naming the field (HTTP 422) and nothing stored."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


Fps = Annotated[float, Field(ge=0, le=1000)]
Ms = Annotated[float, Field(ge=0, le=600_000)]
Count = Annotated[int, Field(ge=0, le=10_000_000)]
Pixels = Annotated[int, Field(ge=0, le=100_000)]


class SystemCheckSettings(_Strict):
    """Protocol section `system_check:`. The defaults are the platform's thresholds; `below`
    defaults to `allow` so that a study (and the demo) runs on any machine unless its protocol
    asks for screening: a below-threshold machine is then only flagged."""

    enabled: bool = True
    min_fps: Annotated[float, Field(ge=0, le=240)] = 30.0  # median frames/s of the render test
    max_rtt_ms: Annotated[float, Field(gt=0, le=10_000)] = 150.0  # median WebSocket round trip
    min_width: Annotated[int, Field(ge=0, le=10_000)] = 800  # the browser window, CSS pixels
    min_height: Annotated[int, Field(ge=0, le=10_000)] = 450
    render_s: Annotated[float, Field(ge=0.5, le=10)] = 3.0  # length of the render test
    below: Literal["exclude", "allow"] = "allow"


class ExcludeTrialsIf(_Strict):
    """Protocol section `exclude_trials_if:`: a trial whose recorded client conditions meet any
    of these is excluded from the analysis (analysis/client.py). Unset criteria do not apply; a
    trial without client conditions is never excluded by them."""

    fps_median_below: Fps | None = None
    fps_p5_below: Fps | None = None
    latency_ms_above: Ms | None = None  # median input-to-pose latency
    dropped_controls_above: Count | None = None  # controls_unsent + controls_dropped
    focus_losses_above: Count | None = None
    visibility_losses_above: Count | None = None


class SystemCheckReport(_Strict):
    """What the page measured before consent ends (web/static/js/system-check.js)."""

    webgl: bool
    renderer: Annotated[str, Field(max_length=200)] | None = None
    render_s: Annotated[float, Field(ge=0, le=60)] = 0.0
    frames: Count = 0
    fps_median: Fps | None = None
    fps_p5: Fps | None = None
    canvas_w: Pixels = 0  # the render test's drawing buffer, device pixels
    canvas_h: Pixels = 0
    window_w: Pixels
    window_h: Pixels
    dpr: Annotated[float, Field(ge=0, le=16)] = 1.0
    rtt_ms: Ms | None = None  # median of the pings
    rtt_ms_max: Ms | None = None
    rtt_n: Annotated[int, Field(ge=0, le=100)] = 0
    gamepads: Annotated[list[Annotated[str, Field(max_length=100)]], Field(max_length=8)] = []
    user_agent: Annotated[str, Field(max_length=512)] = ""


class ClientReport(_Strict):
    """A trial's client conditions (web/static/js/client-conditions.js)."""

    complete: bool  # the page saw the trial's end (false: what it measured before it left)
    page_loads: Annotated[int, Field(ge=1, le=10_000)] = 1
    duration_s: Annotated[float, Field(ge=0, le=86_400)] = 0.0
    frames: Count = 0
    fps_median: Fps | None = None
    fps_p5: Fps | None = None
    fps_source: Literal["view", "page"] | None = None
    latency_ms_median: Ms | None = None
    latency_ms_p95: Ms | None = None
    latency_n: Count = 0
    latency_source: Literal["pose", "status"] | None = None
    controls_sent: Count = 0
    controls_unsent: Count = 0
    controls_dropped: Count = 0
    focus_losses: Count = 0
    visibility_losses: Count = 0
    window_w: Pixels = 0
    window_h: Pixels = 0
    dpr: Annotated[float, Field(ge=0, le=16)] = 1.0
    user_agent: Annotated[str, Field(max_length=512)] = ""


class BadReport(ValueError):
    """A report that does not fit its schema: the message names the field and the problem."""


def parse(model: type[BaseModel], data: Any) -> Any:
    if not isinstance(data, dict):
        raise BadReport("the report must be a JSON object")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "(report)"
        raise BadReport(f"{where}: {e['msg']}") from None


def evaluate(settings: SystemCheckSettings, r: SystemCheckReport) -> list[dict[str, Any]]:
    """The thresholds `r` misses, each {check, value, threshold, text}; `text` is for the
    participant, in plain words."""
    out: list[dict[str, Any]] = []

    def miss(check: str, value: Any, threshold: Any, text: str) -> None:
        out.append({"check": check, "value": value, "threshold": threshold, "text": text})

    if not r.webgl:
        miss("webgl", False, True, "this browser cannot draw 3D graphics (WebGL is off or missing)")
    elif r.fps_median is None or r.fps_median < settings.min_fps:
        fps = "no" if r.fps_median is None else f"about {r.fps_median:.0f}"
        miss(
            "fps",
            r.fps_median,
            settings.min_fps,
            f"the 3D test drew {fps} frames a second; this study asks for {settings.min_fps:.0f}",
        )
    if r.rtt_ms is None or r.rtt_ms > settings.max_rtt_ms:
        what = "could not be measured" if r.rtt_ms is None else f"took {r.rtt_ms:.0f} ms"
        miss(
            "rtt",
            r.rtt_ms,
            settings.max_rtt_ms,
            f"a message to the study server and back {what}; this study asks for at most "
            f"{settings.max_rtt_ms:.0f} ms",
        )
    if r.window_w < settings.min_width or r.window_h < settings.min_height:
        miss(
            "window",
            [r.window_w, r.window_h],
            [settings.min_width, settings.min_height],
            f"the browser window is {r.window_w} × {r.window_h} pixels; this study asks for at "
            f"least {settings.min_width} × {settings.min_height}",
        )
    return out


def reason(failures: list[dict[str, Any]]) -> str:
    """The exclusion reason recorded with a screened-out participant."""
    return "system check: " + "; ".join(
        f"{f['check']} {f['value']} (threshold {f['threshold']})" for f in failures
    )
