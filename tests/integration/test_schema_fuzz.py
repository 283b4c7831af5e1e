"""Hostile HTTP input: schemathesis generates requests from our OpenAPI schema for every
endpoint — the participant API and, with a logged-in admin session and its CSRF token, the
admin API — and checks that nothing answers 5xx and every response conforms to the schema."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from server.api import auth
from tests.integration.admin_support import PASSWORD, AdminEnv, make_env

# What must hold of every answer (its body validated against the operation's documented
# response schema). Not checked: that a schema-valid request is accepted — a protocol upload
# or a step's payload is validated beyond the schema, and rejecting it with a clear 4xx is the
# point.
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
# Left out: endpoints that would end the fuzzing session itself (logout, password change,
# login's rate limiter; login and logout are checked once below), and the live event stream,
# which never ends by design.
EXCLUDE = r"^/api/admin/(logout|password|login|studies/\{study_id\}/stream)$"


@schemathesis.deserializer("text/csv")
def _csv(ctx: Any, response: Any) -> str:
    """CSV answers are documented as strings: without this, schemathesis skips their body."""
    return response.text


def _free(schema: dict[str, Any]) -> bool:
    """A schema that says nothing of the answer: {} or a bare object (titles aside)."""
    said = {k: v for k, v in schema.items() if k not in ("title", "description")}
    if not said:
        return True
    return said.get("type") == "object" and not (
        {"properties", "additionalProperties", "$ref"} & said.keys()
    )


def test_every_operation_has_a_response_schema(env: AdminEnv) -> None:
    """Every operation documents the body of its success: a model, a typed list or map, or
    a string for a file or event stream; never a free object, never no content."""
    spec = env.app.openapi()
    missing = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            ok = {c: r for c, r in op["responses"].items() if c.startswith("2")}
            contents = [r.get("content") or {} for r in ok.values()]
            if not ok or not all(contents):
                missing.append(f"{method.upper()} {path}: no content")
            for content in contents:
                for media, body in content.items():
                    if "schema" not in body or _free(body["schema"]):
                        missing.append(f"{method.upper()} {path}: {media} {body}")
    assert len(spec["paths"]) >= 30 and not missing, "\n".join(missing)


def test_the_answers_left_out_of_the_fuzzing_match_their_schema(env: AdminEnv) -> None:
    """Login and logout end or make sessions, so the fuzzer leaves them out: each is checked
    once here, with the same checks."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", env.app, headers=_cookie(env))
    login = schema["/api/admin/login"]["POST"].Case(
        body={"username": "eve", "password": PASSWORD}, media_type="application/json"
    )
    r = login.call_and_validate(checks=CHECKS)
    assert r.status_code == 200 and r.json()["role"] == "experimenter"
    cookie = r.headers["set-cookie"][0].split(";")[0]  # the new session's
    logout = schema["/api/admin/logout"]["POST"].Case()
    r = logout.call_and_validate(
        checks=CHECKS, headers={"cookie": cookie, auth.CSRF_HEADER: r.json()["csrf_token"]}
    )
    assert r.status_code == 200 and r.json() == {"ok": True}


def _cookie(env: AdminEnv) -> dict[str, str]:
    client = env.client("ada")
    return {"cookie": f"{auth.COOKIE}={client.cookies[auth.COOKIE]}"}


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def test_no_server_errors_and_schema_conformance(env: AdminEnv, artifacts: Path) -> None:
    client = env.client("ada")  # a logged-in admin: the admin API is fuzzed too
    headers = {auth.CSRF_HEADER: env.csrf["ada"]}
    schema = schemathesis.openapi.from_asgi(  # the schema is for logged-in staff only
        "/openapi.json", env.app, headers={"cookie": f"{auth.COOKIE}={client.cookies[auth.COOKIE]}"}
    ).exclude(path_regex=EXCLUDE)
    counts: dict[str, int] = {}
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 25

    def fuzzer(op):  # one hypothesis test per operation
        @given(case=op.as_strategy())
        @settings(
            max_examples=40,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def fuzz(case) -> None:  # a schemathesis Case
            case.call_and_validate(headers=headers, cookies=dict(client.cookies), checks=CHECKS)
            counts[op.label] = counts.get(op.label, 0) + 1

        return fuzz

    for op in operations:
        fuzzer(op)()
    (artifacts / "schema_fuzz.json").write_text(
        json.dumps({"requests": sum(counts.values()), "operations": len(counts)})
    )
