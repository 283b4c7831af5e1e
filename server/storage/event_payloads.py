"""The audit log's payloads are bounded: `capped(payload)` is what `repo.log_event` stores.

A payload is the platform's own dict (what happened, with the counts and reasons that explain
it): participant input reaches one only after its schema's checks (server/study/
step_payloads.py, client_conditions.py), whose fields are bounded. Should one still be larger
than `PSNLAB_EVENT_PAYLOAD_MAX` bytes as JSON, it is stored as a summary instead —
`{"truncated": true, "bytes": N, "keys": [...]}` (its top-level keys, each at most 64
characters, at most 50 of them) — never whole, so no event row is ever above the cap."""

from __future__ import annotations

import json
from typing import Any

MAX_KEYS = 50
MAX_KEY_CHARS = 64


def size(payload: Any) -> int:
    """Bytes of `payload` as the JSON column stores it (UTF-8)."""
    return len(json.dumps(payload, default=str, ensure_ascii=False).encode("utf-8"))


def capped(payload: dict[str, Any] | None, limit: int | None = None) -> dict[str, Any] | None:
    """`payload` itself when its JSON is at most `limit` bytes (default: the setting), else
    its summary (module docstring), which always fits."""
    if payload is None:
        return None
    if limit is None:
        from server.config import get_settings

        limit = get_settings().event_payload_max
    n = size(payload)
    if n <= limit:
        return payload
    keys = [str(k)[:MAX_KEY_CHARS] for k in list(payload)[:MAX_KEYS]]
    return {"truncated": True, "bytes": n, "keys": keys}
