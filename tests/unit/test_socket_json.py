"""The participant socket's JSON text (server/api/participant.py:encode_json)."""

from __future__ import annotations

import json

from server.api.participant import encode_json


def _strict(text: str) -> object:
    def reject(constant: str) -> None:  # the page's JSON.parse takes no NaN or Infinity
        raise ValueError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=reject)


def test_a_non_finite_number_goes_out_as_null_the_page_can_parse() -> None:
    text = encode_json({"type": "status", "alpha": float("nan"), "speed": float("-inf")})
    assert _strict(text) == {"type": "status", "alpha": None, "speed": None}


def test_finite_messages_are_the_compact_json_the_page_read_before() -> None:
    status = {
        "type": "status",
        "phase": "driving",
        "holds": ("tab_hidden",),
        "t": 12.345,
        "yaw": -1.2345,
        "tick": 740,
        "watchdog": False,
        "outcome": {"laps": 0, "progress": 0.125, "label": "é"},
        "note": None,
    }
    text = encode_json(status)
    assert text == json.dumps(status, separators=(",", ":"), ensure_ascii=False)
    assert _strict(text) == {**status, "holds": ["tab_hidden"]}
