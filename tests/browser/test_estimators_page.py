"""The phi_zpd estimators on the dashboard in a real browser (Debian's chromium) against a real
server: the Estimators page lists the shipped defaults; training from a study with too little
data is refused with its reason; training from a calibration study shows the new version's
report and heatmap (and it is listed with them); a study created with that estimator chosen
freezes it; and when that estimator is gone at run time, the participant's trial start fails
and the study page says why."""

from __future__ import annotations

import json
from pathlib import Path

import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.security import hash_password
from server.storage import db, repo
from tests.browser.support import wait_until
from tests.support.calibration import make_calibration
from tests.support.live_server import LiveServer
from tests.support.scripted import Scripted

T = 60_000  # ms: generous, the machine is shared
PASSWORD = "lead-password-42"
PROTOCOL = """# A PSN study on a trained estimator (chosen on the dashboard).
name: PSN on a trained estimator
task: racing
conditions: [psn]
texts:
  consent: Test consent.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 10, countdown_s: 1, reconnect_grace_s: 30}
"""


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"estimators-{name}.png"), full_page=True)


# every image matched has arrived and decoded
IMAGES = (
    '(() => { const im = [...document.querySelectorAll("%s")];'
    " return im.length > 0 && im.every(i => i.complete && i.naturalWidth > 0); })()"
)


def test_train_inspect_and_choose_an_estimator(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path
) -> None:
    url = live_server.env["DATABASE_URL"]
    db.upgrade(url)
    with db.session_scope(url) as s:
        repo.create_experimenter(s, "lead", hash_password(PASSWORD), "experimenter")
        repo.log_event(s, "experimenter:lead", "account.password_changed")
    calibration = make_calibration(url, 3, name="Calibration (racing)")
    small = make_calibration(url, 1, ("blended", "none"), name="Too small")
    with db.session_scope(url) as s:  # as if the first participant's phi had been refitted
        first = repo.study_participants(s, calibration)[0]
        refit = repo.load_zpd_artifact(s, "racing", version=0)
        assert refit is not None
        first.estimator_sha256, refitted = refit.sha256, refit.sha256
        repo.log_event(
            s,
            "system",
            "zpd.refitted",
            study_id=calibration,
            participant_id=first.id,
            payload={"sha256": refit.sha256, "version": 0, "trials": 4},
        )
        first_id = first.id
    live_server.start()
    base = live_server.base
    (tmp_path / "psn.yaml").write_text(PROTOCOL)

    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(base + "/admin")
    page.get_by_label("Username").fill("lead")
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible(timeout=T)

    # -- the Estimators page: the shipped defaults ---------------------------------------------
    page.get_by_role("navigation", name="Dashboard").get_by_role("link", name="Estimators").click()
    expect(page.get_by_role("heading", name="φzpd estimators")).to_be_visible(timeout=T)
    expect(page.locator("#estimator-list tbody tr")).to_have_count(2)
    expect(page.locator("article.zpd")).to_have_count(2)
    expect(page.locator("article.zpd").first).to_contain_text("shipped default")

    # -- too little data: refused, with the reason; nothing stored -----------------------------
    page.goto(f"{base}/admin/studies/{small}")
    expect(page.locator("#live-state")).to_have_text("live", timeout=T)
    expect(page.locator("#zpd-task")).to_have_value("racing")
    expect(page.locator("#zpd-trained")).to_contain_text("No estimator trained", timeout=T)
    page.get_by_role("button", name="Train φ_zpd from this study").click()
    refused = page.locator("#zpd-refused")
    expect(refused).to_contain_text("nothing stored", timeout=T)
    expect(refused).to_contain_text("1 participant")
    shot(page, artifacts, "refused")

    # -- a calibration study: the new version, its report and heatmap --------------------------
    page.goto(f"{base}/admin/studies/{calibration}")
    expect(page.locator("#live-state")).to_have_text("live", timeout=T)
    expect(page.locator(f"#p-{first_id} td.zpd")).to_have_text(
        f"refit v0 · {refitted[:12]}", timeout=T
    )
    expect(page.locator("#zpd-notices li[data-type=zpd_refit]")).to_contain_text(
        "φ_zpd refitted → version 0"
    )
    page.get_by_role("button", name="Train φ_zpd from this study").click()
    stored = page.locator("#zpd-stored")
    expect(stored).to_contain_text("Stored racing version 1", timeout=T)
    card = page.locator("#zpd-train-result article.zpd")
    expect(card.locator("table.report tbody tr")).to_have_count(2)
    expect(card.locator("tr.rho_sa")).to_contain_text("3")  # participants
    expect(card.locator(".phi-share")).to_contain_text("of the training states")
    expect(page.locator("#zpd-trained li")).to_have_count(1, timeout=T)
    wait_until(page, IMAGES % "#zpd-train-result img.heatmap")
    card.scroll_into_view_if_needed()
    shot(page, artifacts, "trained")
    with sa.create_engine(url).connect() as c:
        sha, version, sid = c.execute(
            sa.text("select sha256, version, study_id from zpd_artifacts where version = 1")
        ).one()
    assert version == 1 and sid == calibration
    assert sha.startswith(stored.locator("code").inner_text())

    # -- listed with its report and heatmap ----------------------------------------------------
    page.goto(base + "/admin/estimators")
    expect(page.locator("#estimator-list tbody tr")).to_have_count(3)
    mine = page.locator(f"#zpd-{sha}")
    expect(mine).to_contain_text("racing · version 1")
    expect(mine).to_contain_text(f"trained from study {calibration}")
    expect(mine.locator("table.report")).to_contain_text("folds by participant")
    mine.scroll_into_view_if_needed()
    wait_until(page, IMAGES % f"[id='zpd-{sha}'] img.heatmap")
    shot(page, artifacts, "list")

    # -- a study created with it chosen freezes it ---------------------------------------------
    page.goto(base + "/admin")
    page.get_by_label("Protocol file (YAML)").set_input_files(str(tmp_path / "psn.yaml"))
    select = page.get_by_label("φzpd estimator")
    expect(select.locator("option")).to_have_count(4)  # as the protocol says + 3 stored
    select.select_option(sha)
    shot(page, artifacts, "create")
    page.get_by_role("button", name="Create study").click()
    expect(page.get_by_role("heading", name="PSN on a trained estimator")).to_be_visible(timeout=T)
    frozen = page.locator("#zpd-frozen")
    expect(frozen.locator("li[data-mode=psn]")).to_contain_text(f"version 1 · {sha[:12]}")
    expect(frozen.locator("li[data-mode=blended]")).to_contain_text("version 1")
    study_id = int(page.locator("#study").get_attribute("data-study-id") or 0)
    with sa.create_engine(url).connect() as c:
        (frozen_json,) = c.execute(
            sa.text("select estimators from studies where id = :i"), {"i": study_id}
        ).one()
    assert json.loads(frozen_json) == {m: {"sha256": sha, "version": 1} for m in ("blended", "psn")}

    # -- the estimator gone at run time: the trial start fails, the study page says why --------
    expect(page.locator("#live-state")).to_have_text("live", timeout=T)
    page.get_by_label("Number of new single-use links").fill("1")
    page.get_by_role("button", name="Generate links").click()
    expect(page.locator("#participants tbody tr")).to_have_count(1, timeout=T)
    expect(page.locator("#participants td.zpd")).to_have_text("study's")
    gone = "0" * 64
    with sa.create_engine(url).begin() as c:
        code = c.execute(
            sa.text("select code from participants where study_id = :i"), {"i": study_id}
        ).scalar_one()
        c.execute(
            sa.text("update studies set estimators = :e where id = :i"),
            {"e": f'{{"psn": {{"sha256": "{gone}", "version": 9}}}}', "i": study_id},
        )
    sp = Scripted(base, code)
    sp.to_first_trial()
    r = sp.http.post(f"/api/p/{code}/trial", json={})
    assert r.status_code == 503 and "researcher" in r.json()["detail"]
    assert "Traceback" not in r.text
    notice = page.locator("#zpd-notices li[data-type=trial_start_failed]")
    expect(notice).to_contain_text("a trial could not start", timeout=T)
    expect(notice).to_contain_text("000000000000 is not in the database")
    expect(page.locator("#toast")).to_contain_text("could not start")
    page.locator("#zpd-notices").scroll_into_view_if_needed()
    shot(page, artifacts, "start-failed")
    # the participant's own page says it too, and which estimator they run with
    page.locator("#participants tbody a").first.click()
    expect(page.locator("#p-zpd")).to_contain_text("the study's (psn version 9", timeout=T)
    expect(page.locator("#zpd-notices li")).to_contain_text("is not in the database")
    shot(page, artifacts, "participant")
    assert not errors, errors
