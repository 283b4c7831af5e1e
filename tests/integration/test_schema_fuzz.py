"""Hostile HTTP input: schemathesis generates requests from our OpenAPI schema for every
endpoint — the participant API and, with a logged-in admin session and its CSRF token, the
admin API — and checks that nothing answers 5xx and every response conforms to the schema."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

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
from tests.integration.admin_support import AdminEnv, make_env

# Left out: endpoints that would end the fuzzing session itself (logout, password change,
# login's rate limiter), and the live event stream, which never ends by design.
# What must hold of every answer. Not checked: that a schema-valid request is accepted — a
# protocol upload or a step's payload is validated beyond the schema, and rejecting it with a
# clear 4xx is the point.
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
EXCLUDE = r"^/api/admin/(logout|password|login|studies/\{study_id\}/stream)$"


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
