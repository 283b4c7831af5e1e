"""What the participant page may send with each step (`POST /api/p/{code}/steps/{step}`
`{payload}`), checked before the engine sees it: the fields the step uses and nothing else.

- consent: `{agree: true}` (false or missing: the engine's "consent must be given");
- instructions: `{}`;
- controls: `{device}` — the input the page detected (keyboard, gamepad, wheel, ...), text
  cut to 40 characters (an audit detail, not a measurement);
- questionnaire: `{answers: {item_id: value}}` (the engine checks each answer against its
  item);
- any other step (a later session's return step `session:K`, a trial, an unknown name): an
  empty payload, whatever was sent (nothing of it is used or stored).

An unknown field, or a value of the wrong type, is refused (422 naming the field) and nothing
is stored: a payload is never written to the audit log with more than its schema allows."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, field_validator

DEVICE_CHARS = 40


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Consent(_Strict):
    agree: StrictBool = False


class Instructions(_Strict):
    pass


class Controls(_Strict):
    device: str = "keyboard"

    @field_validator("device", mode="before")
    @classmethod
    def _cut(cls, v: Any) -> Any:
        return v[:DEVICE_CHARS] if isinstance(v, str) else v


class Questionnaire(_Strict):
    # values are checked item by item by the engine (likert, text, nasa_tlx)
    answers: Annotated[dict[str, Any], Field(max_length=500)] = {}


SCHEMAS: dict[str, type[_Strict]] = {
    "consent": Consent,
    "instructions": Instructions,
    "controls": Controls,
    "questionnaire": Questionnaire,
}


class BadPayload(ValueError):
    """A step payload that does not fit its schema: the message names the field."""


def check(step: str, payload: Any) -> dict[str, Any]:
    """The payload of `step` as its schema keeps it (raises BadPayload); a step without a
    schema (a session's return step, a trial, the debrief, an unknown name) gets `{}`."""
    schema = SCHEMAS.get(step)
    if schema is None:
        return {}
    if not isinstance(payload, dict):
        raise BadPayload("payload must be a JSON object")
    try:
        return schema.model_validate(payload).model_dump()
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "(payload)"
        msg = "unknown field" if e["type"] == "extra_forbidden" else e["msg"]
        raise BadPayload(f"payload.{where[:60]}: {msg}") from None
