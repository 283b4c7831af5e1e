"""The experimenter's dashboard in a real browser (Debian's chromium), against a real server,
while a scripted participant drives through the participant API and the control WebSocket:
log in (one-time password, then one's own), create a study from a protocol file (errors shown
first), generate links and download them, watch the participant's status change live, pause and
resume, abort and redo a trial, open a replay, download exports and read them with pandas."""

from __future__ import annotations

import asyncio
import io
import threading
import zipfile
from pathlib import Path

import pandas as pd
import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.security import hash_password
from server.storage import db, repo
from tests.browser.support import wait_until
from tests.support.live_server import LiveServer
from tests.support.scripted import Scripted

T = 60_000  # ms: generous, the machine is shared
PROTOCOL = """# A test protocol: two 2-minute trials (long: an abort never races the clock).
name: Dashboard test
task: racing
conditions: [none, psn]
show_assistance: true
texts:
  consent: Test consent.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
  - {name: practice, trials: 1, assistance: condition}
trial: {time_limit_s: 120, countdown_s: 1, reconnect_grace_s: 30}
"""
BAD_PROTOCOL = "name: Broken\ntask: flying\nconditions: [none]\n"


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"admin-{name}.png"), full_page=True)


def drive_in_background(sp: Scripted) -> threading.Thread:
    """The participant holds the control socket and steers a little until the trial ends."""
    th = threading.Thread(
        target=lambda: asyncio.run(
            sp.drive(180, steer=0.15, throttle=0.8, until_end=True, start=False)
        ),
        daemon=True,
    )
    th.start()
    return th


def intervene(page: Page, button: str, reason: str) -> None:
    page.locator("#reason").fill(reason)
    page.locator(button).click()


def test_experimenter_runs_a_study(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path
) -> None:
    url = live_server.db_url
    db.upgrade(url)
    with db.session_scope(url) as s:
        repo.create_experimenter(s, "lead", hash_password("one-time-pw-123"), "admin")
    live_server.start()
    base = live_server.base
    (tmp_path / "study.yaml").write_text(PROTOCOL)
    (tmp_path / "broken.yaml").write_text(BAD_PROTOCOL)

    page = browser.new_page(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))

    # -- log in with the one-time password, then set one's own ---------------------------------
    page.goto(base + "/admin")
    expect(page).to_have_url(base + "/admin/login?next=/admin")
    page.get_by_label("Username").fill("lead")
    page.get_by_label("Password").fill("wrong password")
    page.get_by_role("button", name="Log in").click()
    expect(page.locator("#login-error")).to_contain_text("wrong username or password")
    page.get_by_label("Username").fill("lead")
    page.get_by_label("Password").fill("one-time-pw-123")
    shot(page, artifacts, "1-login")
    page.get_by_role("button", name="Log in").click()
    expect(page.locator("#pw-first")).to_be_visible()
    page.get_by_label("Current password").fill("one-time-pw-123")
    page.get_by_label("New password", exact=True).fill("my-own-password-42")
    page.get_by_label("New password again").fill("my-own-password-42")
    page.get_by_role("button", name="Save password").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible()

    # -- create a study: an invalid protocol is explained, a valid one is frozen ---------------
    page.get_by_label("Protocol file (YAML)").set_input_files(str(tmp_path / "broken.yaml"))
    page.get_by_role("button", name="Create study").click()
    expect(page.locator("#protocol-errors")).to_contain_text("task")
    expect(page.locator("#protocol-errors")).to_contain_text("phases: Field required")
    shot(page, artifacts, "2-protocol-errors")
    page.get_by_label("Protocol file (YAML)").set_input_files(str(tmp_path / "study.yaml"))
    page.get_by_role("button", name="Create study").click()
    expect(page.get_by_role("heading", level=1)).to_contain_text("Dashboard test")
    expect(page.locator("#protocol-yaml")).to_contain_text(
        "time_limit_s: 120", use_inner_text=False
    )
    study_url = page.url

    # -- links: generate two, download them as CSV ----------------------------------------------
    page.get_by_label("Number of new single-use links").fill("2")
    page.get_by_role("button", name="Generate links").click()
    expect(page.locator("#participants tbody tr")).to_have_count(2, timeout=T)
    with page.expect_download() as dl:
        page.locator("#links-csv").click()
    links = pd.read_csv(dl.value.path())
    assert len(links) == 2 and set(links["condition"]) <= {"none", "psn"}
    assert links["link"].str.contains("/p/").all()
    code, pid = links["code"].iloc[0], int(links["participant_id"].iloc[0])
    expect(page.locator("#live-state")).to_have_text("live", timeout=T)

    # -- the participant starts; the table follows without a reload -----------------------------
    sp = Scripted(base, code)
    row = page.locator(f"#p-{pid}")
    expect(row.locator("td.st")).to_contain_text("invited")
    sp.state()
    sp.to_first_trial()
    expect(row.locator("td.step")).to_contain_text("trial:0", timeout=T)
    expect(row.locator("td.st")).to_contain_text("active")
    shot(page, artifacts, "3-study-live-table")

    # -- live monitor: the participant drives, the experimenter pauses, resumes, aborts ---------
    page.locator(f"#p-{pid} a").click()
    expect(page.get_by_role("heading", level=1)).to_contain_text(f"Participant {pid}")
    driver = drive_in_background(sp)
    sp.start_trial()
    expect(page.locator("#live-phase")).to_have_attribute("data-phase", "driving", timeout=T)
    intervene(page, "#btn-pause", "participant asked a question")
    expect(page.locator("#int-result")).to_have_text("Trial paused.", timeout=T)
    expect(page.locator("#live-phase")).to_have_attribute("data-phase", "paused", timeout=T)
    expect(page.locator("#p-live")).to_have_text("trial paused", timeout=T)
    shot(page, artifacts, "4-paused")
    intervene(page, "#btn-resume", "question answered")
    expect(page.locator("#int-result")).to_have_text("Trial resumed.", timeout=T)
    expect(page.locator("#live-phase")).to_have_attribute("data-phase", "driving", timeout=T)
    wait_until(page, "document.querySelector('#view iframe') !== null", timeout=T)
    page.wait_for_timeout(2000)  # let the traces fill a little for the screenshot
    expect(page.locator("#ro-alpha")).to_be_visible()
    shot(page, artifacts, "5-live-monitor")

    intervene(page, "#btn-abort", "wrong hands on the keyboard")
    expect(page.locator("#int-result")).to_contain_text("the participant will redo it", timeout=T)
    expect(page.locator("#trials tbody tr")).to_have_count(1, timeout=T)
    expect(page.locator("#trials tbody tr").first).to_contain_text("interrupted")
    expect(page.locator("#trials tbody tr").first).to_contain_text("aborted")
    shot(page, artifacts, "6-aborted")
    driver.join(30)
    assert any(m["type"] == "paused" for m in sp.messages)
    assert any(m["type"] == "trial_end" and m["status"] == "interrupted" for m in sp.messages)

    # The redo: attempt 2 of the same trial, sped up (a bot may run faster than real time).
    with sa.create_engine(url).begin() as c:
        c.execute(
            sa.text("update participants set is_bot = :t where id = :i"), {"t": True, "i": pid}
        )
    driver = drive_in_background(sp)
    sp.http.post(f"/api/p/{code}/trial", json={"time_scale": 50}).raise_for_status()
    driver.join(120)
    expect(page.locator("#trials tbody tr")).to_have_count(2, timeout=T)
    second = page.locator("#trials tbody tr").nth(1)
    expect(second.locator("td").nth(2)).to_have_text("2")
    expect(second.locator(".tstatus")).to_contain_text("completed", timeout=T)
    expect(page.locator("#p-step")).to_have_text("trial:1", timeout=T)

    # -- replay of the completed attempt ----------------------------------------------------------
    second.get_by_role("link", name="Replay").click()
    expect(page.locator("#replay-status")).to_contain_text("expert trajectory", timeout=T)
    wait_until(page, "document.querySelector('#view iframe') !== null", timeout=T)
    # The 3D view renders in software (swiftshader) in this page's renderer: on a loaded
    # machine frames are slow, so press the controls without waiting for a frame to hit-test.
    page.locator("#rp-speed").select_option("4")
    page.get_by_role("button", name="Play").dispatch_event("click")
    expect(page.locator("#replay-status")).to_have_attribute("data-playing", "1", timeout=T)
    wait_until(page, "parseFloat(document.querySelector('#rp-scrub').value) > 2", timeout=T)
    page.get_by_role("button", name="Pause").dispatch_event("click")
    expect(page.locator("#replay-status")).to_have_attribute("data-playing", "0", timeout=T)
    page.locator("#rp-scrub").fill("7")
    page.locator("#rp-scrub").dispatch_event("change")
    expect(page.locator("#rp-time")).to_contain_text("7.0 /", timeout=T)
    page.wait_for_timeout(2000)  # the 3D view draws the sought pose
    shot(page, artifacts, "7-replay")

    # -- exports, read back with pandas -----------------------------------------------------------
    page.goto(study_url)
    with page.expect_download(timeout=60_000) as dl:
        page.locator("#export-parquet").click()
    with zipfile.ZipFile(dl.value.path()) as z:
        names = set(z.namelist())
        assert {
            "manifest.json",
            "samples.parquet",
            "trials.parquet",
            "participants_wide.parquet",
        } <= names
        trials = pd.read_parquet(io.BytesIO(z.read("trials.parquet")))
        samples = pd.read_parquet(io.BytesIO(z.read("samples.parquet")))
    mine = trials[trials["participant_id"] == pid].sort_values("attempt")
    assert list(mine["status"]) == ["interrupted", "completed"]
    assert list(mine["end_reason"])[0] == "aborted"
    done = int(mine["trial_id"].iloc[1])
    assert (samples["trial_id"] == done).sum() == 120 * 60  # every tick of the redo
    with page.expect_download(timeout=60_000) as dl:
        page.locator("#export-samples").click()
    csv_samples = pd.read_csv(dl.value.path())
    assert len(csv_samples) == len(samples)
    assert {"steer_raw", "steer", "alpha", "phi_zpd"} <= set(csv_samples.columns)

    # -- the audit log, filtered to the interventions ---------------------------------------------
    page.goto(base + "/admin/audit")
    page.get_by_label("Action starts with").fill("intervention.")
    page.get_by_role("button", name="Filter").click()
    body = page.locator("#audit tbody")
    for action in ("intervention.pause", "intervention.resume", "intervention.abort"):
        expect(body).to_contain_text(action)
    expect(body).to_contain_text("wrong hands on the keyboard")
    expect(body).not_to_contain_text("trial.started")
    shot(page, artifacts, "8-audit")
    assert not errors, errors
