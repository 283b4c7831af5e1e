"""The dashboard's phi_zpd estimators on a real SQLite file, through the real app: listing the
stored artifacts with their report, their heatmap, training one from a calibration study (and
the refusal when it has too little data; an analyst may not train), creating a study with a
chosen estimator (an unknown one, or one of another task, refused before anything is written),
and what the study, estimators and replay pages show of them."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import sqlalchemy as sa

from server.storage import db, repo
from server.storage.models import Participant, Trial
from server.study import estimators
from tests.integration.admin_support import PROTOCOL_YAML, AdminEnv, make_env
from tests.support.calibration import make_calibration

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def env(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[AdminEnv]:
    yield from make_env(sqlite_url, monkeypatch)


def rows(env: AdminEnv, sql: str, **params: object) -> list[sa.Row]:
    with sa.create_engine(env.url).connect() as c:
        return list(c.execute(sa.text(sql), params))


def post_keyed(env: AdminEnv, user: str, path: str, body: object, key: str):
    headers = {"X-CSRF-Token": env.csrf[user], "Idempotency-Key": key}
    return env.client(user).post(path, json=body, headers=headers)


def train(env: AdminEnv, sid: int) -> dict:
    with db.session_scope(env.url) as s:
        return estimators.describe(estimators.train_from_study(s, sid, "racing"))


def test_training_from_a_study_stores_a_version_or_refuses(env: AdminEnv) -> None:
    calibration = make_calibration(env.url, 3)
    small = make_calibration(env.url, 1, ("blended", "none"))
    path = f"/api/admin/studies/{calibration}/estimators"
    body = {"task": "racing", "include_psn": False}

    # who may train: experimenters and admins, with the session's CSRF token
    assert env.post("ana", path, body).status_code == 403  # an analyst reads only
    assert env.anon.post(path, json=body).status_code == 401
    assert env.client("eve").post(path, json=body).status_code == 403  # no CSRF token
    assert env.post("eve", path, {"task": "flying"}).status_code == 422
    assert env.post("eve", "/api/admin/studies/999/estimators", body).status_code == 404

    # too little data: the reason, and nothing stored
    r = env.post("eve", f"/api/admin/studies/{small}/estimators", body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "nothing stored" in detail and "rho_sa" in detail and "1 participant" in detail
    assert [v for (v,) in rows(env, "select version from zpd_artifacts where task = 'racing'")] == [
        0
    ]

    # enough: the next version with its report; a repeat with the same key is the same answer
    r = post_keyed(env, "eve", path, body, "train-key-0001")
    assert r.status_code == 201, r.text
    art = r.json()
    assert art["task"] == "racing" and art["version"] == 1 and art["source"] == "trained"
    assert art["study_id"] == calibration and art["participant_id"] is None
    rep = art["report"]
    assert rep["folds"] == 3 and rep["grouped_by"] == "participant"
    assert rep["rho_sa"]["participants"] == 3 and rep["rho_ua"]["participants"] == 3
    assert 0 < rep["phi_positive_share"] < 1
    assert art["provenance"]["options"]["include_psn"] is False
    again = post_keyed(env, "eve", path, body, "train-key-0001")
    assert again.status_code == 201 and again.headers.get("Idempotent-Replayed") == "true"
    assert again.json()["sha256"] == art["sha256"]
    (saved,) = rows(
        env, "select actor from events where action = 'zpd.saved' and study_id = :s", s=calibration
    )
    assert saved.actor == "experimenter:eve"

    # the listing (any staff role), by task
    listed = env.client("ana").get("/api/admin/estimators").json()
    assert [(d["task"], d["version"]) for d in listed] == [
        ("parking", 0),
        ("racing", 0),
        ("racing", 1),
    ]
    assert {d["source"] for d in listed if d["version"] == 0} == {"shipped"}
    parking = env.client("ana").get("/api/admin/estimators?task=parking").json()
    assert [d["task"] for d in parking] == ["parking"]
    assert env.client("ana").get("/api/admin/estimators?task=flying").status_code == 422
    assert env.anon.get("/api/admin/estimators").status_code == 401


def test_heatmaps_of_stored_estimators(env: AdminEnv) -> None:
    art = train(env, make_calibration(env.url, 3))
    ana = env.client("ana")
    r = ana.get(f"/api/admin/estimators/{art['sha256']}/heatmap.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content.startswith(PNG) and len(r.content) > 10_000
    assert ana.get(f"/api/admin/estimators/{art['sha256']}/heatmap.png").content == r.content
    assert ana.get(f"/api/admin/estimators/{'0' * 64}/heatmap.png").status_code == 404
    assert ana.get("/api/admin/estimators/abc/heatmap.png").status_code == 422
    assert env.anon.get(f"/api/admin/estimators/{art['sha256']}/heatmap.png").status_code == 401
    # a row whose content no longer matches its hash is refused, not drawn
    with db.session_scope(env.url) as s:
        repo.save_zpd_artifact(
            s, "racing", "linear", {"kind": "linear"}, {}, sha256="f" * 64, features="x"
        )
    r = ana.get(f"/api/admin/estimators/{'f' * 64}/heatmap.png")
    assert r.status_code == 409 and "corrupt" in r.json()["detail"]


def test_a_study_created_with_a_chosen_estimator_freezes_it(env: AdminEnv) -> None:
    art = train(env, make_calibration(env.url, 3))
    sha = art["sha256"]
    before = len(rows(env, "select id from studies"))
    upload = {"protocol": ("psn.yaml", PROTOCOL_YAML.encode())}

    # an unknown one, or one of another task: 422 naming it, nothing written
    r = env.post("eve", "/api/admin/studies", files=upload, data={"estimator": "7"})
    assert r.status_code == 422
    text = "\n".join(r.json()["errors"])
    assert "'7'" in text and "version 1" in text and "psn.yaml" in text
    parking = env.client("eve").get("/api/admin/estimators?task=parking").json()[0]["sha256"]
    r = env.post("eve", "/api/admin/studies", files=upload, data={"estimator": parking})
    assert r.status_code == 422 and "parking" in "\n".join(r.json()["errors"])
    assert len(rows(env, "select id from studies")) == before

    # the chosen one is frozen for both assisted modes, and the frozen protocol says so
    r = env.post("eve", "/api/admin/studies", files=upload, data={"estimator": sha})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    got = env.client("ana").get(f"/api/admin/studies/{sid}/estimators").json()
    assert got["frozen"]["psn"] == {"sha256": sha, "version": 1}
    assert got["frozen"]["blended"] == {"sha256": sha, "version": 1}
    protocol = env.client("ana").get(f"/api/admin/studies/{sid}").json()["protocol"]
    assert protocol["assist"]["psn"]["estimator"] == sha

    # empty: as the protocol says (its default)
    r = env.post("eve", "/api/admin/studies", files=upload, data={"estimator": ""})
    assert r.status_code == 201
    got = env.client("ana").get(f"/api/admin/studies/{r.json()['id']}/estimators").json()
    assert got["frozen"]["psn"]["version"] == 0

    # the form: the studies page offers every stored estimator by task; a choice is kept
    eve = env.client("eve")
    page = eve.get("/admin").text
    assert 'name="estimator"' in page and f'value="{sha}"' in page
    assert '<optgroup label="racing">' in page and '<optgroup label="parking">' in page
    r = eve.post(
        "/admin/studies",
        data={"csrf_token": env.csrf["eve"], "estimator": sha},
        files=upload,
        follow_redirects=False,
    )
    assert r.status_code == 303
    page = eve.get(r.headers["location"]).text
    assert 'id="zpd-frozen"' in page and "version 1" in page and sha[:12] in page
    r = eve.post(
        "/admin/studies", data={"csrf_token": env.csrf["eve"], "estimator": "7"}, files=upload
    )
    assert r.status_code == 422 and "no racing estimator" in r.text


def test_study_refits_notices_and_the_replay_show_the_estimator(env: AdminEnv) -> None:
    art = train(env, make_calibration(env.url, 3))
    sha, sid = art["sha256"], env.study_id
    (p1, _), (p2, _) = env.participants[:2]
    with db.session_scope(env.url) as s:
        s.get_one(Participant, p1).estimator_sha256 = sha
        repo.log_event(
            s,
            "system",
            "zpd.refitted",
            study_id=sid,
            participant_id=p1,
            payload={"sha256": sha, "version": 1, "trials": 4},
        )
        repo.log_event(
            s,
            "system",
            "zpd.refit_failed",
            study_id=sid,
            participant_id=p2,
            payload={"reason": "ValueError: singular", "kept": "the study's"},
        )
        repo.log_event(
            s,
            "system",
            "trial.start_failed",
            study_id=sid,
            participant_id=p2,
            payload={"reason": "phi_zpd estimator 0123456789ab is not in the database"},
        )
        trial = Trial(
            participant_id=p1,
            study_id=sid,
            task="racing",
            phase="practice",
            phase_index=0,
            seq=1,
            assistance="psn",
            status="completed",
            metrics={},
            estimator_sha256=sha,
            estimator_version=1,
        )
        s.add(trial)
        s.flush()
        tid = trial.id

    ana = env.client("ana")
    got = ana.get(f"/api/admin/studies/{sid}/estimators").json()
    assert got["frozen"] == {}  # the admin tests' study was made before freezing: at its trial
    assert got["refits"] == [{"participant_id": p1, "sha256": sha, "version": 1}]
    assert [n["type"] for n in got["notices"]] == [
        "trial_start_failed",
        "zpd_refit_failed",
        "zpd_refit",
    ]
    assert "not in the database" in got["notices"][0]["reason"]
    assert got["notices"][2]["trials"] == 4 and got["notices"][2]["sha256"] == sha
    mine = ana.get(f"/api/admin/studies/{sid}/estimators?participant_id={p2}").json()
    assert mine["refits"] == [] and len(mine["notices"]) == 2
    assert ana.get("/api/admin/studies/999/estimators").status_code == 404
    trained_here = ana.get(f"/api/admin/studies/{art['study_id']}/estimators").json()
    assert [d["sha256"] for d in trained_here["trained"]] == [sha]

    page = ana.get(f"/admin/studies/{sid}").text
    assert 'id="zpd-panel"' in page and "Not frozen yet" in page and "default" in page
    assert 'id="zpd-train"' not in page  # an analyst cannot train
    assert 'id="zpd-train"' in env.client("eve").get(f"/admin/studies/{sid}").text

    page = ana.get("/admin/estimators").text
    assert f'id="zpd-{sha}"' in page and f"/api/admin/estimators/{sha}/heatmap.png" in page
    assert "ρ_sa (assisted)" in page and "folds by participant" in page
    assert "shipped default" in page  # version 0 has no report, and says why
    assert f'id="zpd-{sha}"' not in ana.get("/admin/estimators?task=parking").text

    page = ana.get(f"/admin/trials/{tid}/replay").text
    assert 'id="replay-estimator"' in page and "version 1" in page and sha[:12] in page
