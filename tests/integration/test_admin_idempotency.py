"""The dashboard's creating actions (links, accounts, studies) are safe against a double click:
the same request with the same Idempotency-Key creates one thing and gets the first answer
(server/api/idempotency.py)."""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator

import pytest
import sqlalchemy as sa

from server.api.idempotency import HEADER, REPLAYED_HEADER, IdempotencyStore
from tests.integration.admin_support import PROTOCOL_YAML, AdminEnv, make_env


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def count(env: AdminEnv, sql: str) -> int:
    with sa.create_engine(env.url).connect() as c:
        return int(c.execute(sa.text(sql)).scalar())


def links(env: AdminEnv, user: str, n: int, key: str | None):
    client = env.client(user)  # logs in: the CSRF token is known from here on
    headers = {"X-CSRF-Token": env.csrf[user]}
    if key:
        headers[HEADER] = key
    return client.post(f"/api/admin/studies/{env.study_id}/links", json={"n": n}, headers=headers)


def test_generate_links_twice_with_one_key_makes_one_batch(env: AdminEnv) -> None:
    before = count(env, "select count(*) from participants")
    first = links(env, "eve", 4, "links-key-0001")
    again = links(env, "eve", 4, "links-key-0001")
    assert first.status_code == again.status_code == 200
    assert again.json() == first.json() and len(first.json()) == 4  # the first batch, again
    assert REPLAYED_HEADER not in first.headers and again.headers[REPLAYED_HEADER] == "true"
    assert count(env, "select count(*) from participants") == before + 4
    assert (
        count(
            env,
            "select count(*) from events where action = 'participant.created'"
            f" and participant_id > {first.json()[0]['id'] - 1}",
        )
        == 4
    )  # audited once
    # a new key is a new batch; no key, as before, always makes one
    assert len(links(env, "eve", 4, "links-key-0002").json()) == 4
    assert len(links(env, "eve", 1, None).json()) == 1
    assert count(env, "select count(*) from participants") == before + 9
    # the key belongs to its account: another experimenter's same key is their own request
    assert links(env, "eli", 2, "links-key-0001").status_code == 200
    assert count(env, "select count(*) from participants") == before + 11
    # the same key for a different request is refused, and creates nothing
    r = links(env, "eve", 5, "links-key-0001")
    assert r.status_code == 422 and "different request" in r.json()["detail"]
    assert links(env, "eve", 1, "bad key!").status_code == 422  # not a key
    assert count(env, "select count(*) from participants") == before + 11


def test_a_double_click_at_once_makes_one_batch(env: AdminEnv) -> None:
    before = count(env, "select count(*) from participants")
    env.client("eve")
    barrier = threading.Barrier(2)
    answers: list[list[dict]] = []

    def click() -> None:
        barrier.wait()
        r = links(env, "eve", 3, "double-click-key")
        assert r.status_code == 200, r.text
        answers.append(r.json())

    ts = [threading.Thread(target=click) for _ in range(2)]
    [t.start() for t in ts]
    [t.join(30) for t in ts]
    assert len(answers) == 2 and answers[0] == answers[1]
    assert count(env, "select count(*) from participants") == before + 3


def test_a_failed_request_is_not_remembered(env: AdminEnv) -> None:
    sid = env.study_id
    assert env.post("eve", f"/api/admin/studies/{sid}/status", {"status": "closed"}).is_success
    assert links(env, "eve", 2, "retry-after-open").status_code == 409
    assert env.post("eve", f"/api/admin/studies/{sid}/status", {"status": "open"}).is_success
    r = links(env, "eve", 2, "retry-after-open")
    assert r.status_code == 200 and len(r.json()) == 2 and REPLAYED_HEADER not in r.headers


def test_create_account_twice_with_one_key_makes_one_account(env: AdminEnv) -> None:
    env.client("ada")
    headers = {"X-CSRF-Token": env.csrf["ada"], HEADER: "account-key-01"}
    body = {"username": "newbie", "role": "analyst"}
    first = env.client("ada").post("/api/admin/accounts", json=body, headers=headers)
    again = env.client("ada").post("/api/admin/accounts", json=body, headers=headers)
    assert first.status_code == again.status_code == 201
    assert again.json() == first.json()  # the same one-time password, not "exists already"
    assert count(env, "select count(*) from experimenters where username = 'newbie'") == 1
    # without the key the repeat is what it always was
    r = env.post("ada", "/api/admin/accounts", body)
    assert r.status_code == 409


def test_create_study_twice_with_one_key_makes_one_study(env: AdminEnv) -> None:
    before = count(env, "select count(*) from studies")
    env.client("eve")
    headers = {"X-CSRF-Token": env.csrf["eve"], HEADER: "study-key-0001"}
    files = {"protocol": ("short.yaml", PROTOCOL_YAML.encode())}
    first = env.client("eve").post(
        "/api/admin/studies", files=files, data={"name": "A"}, headers=headers
    )
    again = env.client("eve").post(
        "/api/admin/studies", files=files, data={"name": "A"}, headers=headers
    )
    assert first.status_code == again.status_code == 201 and first.json() == again.json()
    assert count(env, "select count(*) from studies") == before + 1
    other = env.client("eve").post(
        "/api/admin/studies", files=files, data={"name": "B"}, headers=headers
    )
    assert other.status_code == 422  # same key, another name: a different request


def test_the_new_study_form_submitted_twice_makes_one_study(env: AdminEnv) -> None:
    before = count(env, "select count(*) from studies")
    page = env.client("eve").get("/admin").text
    key = re.search(r'name="idempotency_key" value="([^"]+)"', page).group(1)
    assert "data-submit-once" in page
    form = {"csrf_token": env.csrf["eve"], "idempotency_key": key, "name": "Form"}
    files = {"protocol": ("short.yaml", PROTOCOL_YAML.encode())}
    r1 = env.client("eve").post("/admin/studies", data=form, files=files, follow_redirects=False)
    r2 = env.client("eve").post("/admin/studies", data=form, files=files, follow_redirects=False)
    assert r1.status_code == r2.status_code == 303
    assert r1.headers["location"] == r2.headers["location"]  # both to the one new study
    assert count(env, "select count(*) from studies") == before + 1
    again = env.client("eve").get("/admin").text
    assert key not in again  # each rendering of the form has its own key


def test_the_store_runs_an_action_once_for_repeats_at_once() -> None:
    store = IdempotencyStore()
    calls: list[int] = []

    def slow() -> str:
        calls.append(1)
        time.sleep(0.2)
        return "made"

    out: list[tuple[str, bool]] = []
    ts = [
        threading.Thread(target=lambda: out.append(store.run(1, "k" * 8, "f", slow)))
        for _ in range(3)
    ]
    [t.start() for t in ts]
    [t.join(5) for t in ts]
    assert len(calls) == 1 and sorted(out) == [("made", False), ("made", True), ("made", True)]
    expired = IdempotencyStore(ttl_s=0.0)
    expired.run(1, "k" * 8, "f", slow)
    time.sleep(0.01)
    expired.run(1, "k" * 8, "f", slow)  # forgotten after its time: runs again
    assert len(calls) == 3
