"""A study over days in a real browser on a real server, its clock moved by the clock file
(server/study/clock.py; nobody waits): a participant completes session 1 and their link shows
when to come back; with the clock moved into the window the same link starts session 2; a
second participant, with the clock moved past their window, is told the window was missed
and the experimenter's dashboard lists them as missed."""

from __future__ import annotations

import re
from pathlib import Path

import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.security import hash_password
from server.storage import db, repo
from server.study import clock
from server.testing.harness import LiveServer
from tests.browser.test_participant import consent_to_controls, drive_until_trial_ends

PROTOCOL = "tests/data/sessions_racing.yaml"
H = 3600.0


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"sessions-{name}.png"), full_page=True)


def _drive_one(page: Page) -> None:
    page.bring_to_front()  # the focused page drives: another one's focus holds the trial
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=60_000)
    page.keyboard.down("ArrowUp")
    drive_until_trial_ends(page)


def _session_1(page: Page, link: str, artifacts: Path) -> None:
    page.goto(link)
    consent_to_controls(page, artifacts)
    expect(page.locator("#h-trial")).to_contain_text("Trial 1 of 3")
    _drive_one(page)
    expect(page.locator("#step-session")).to_be_visible(timeout=20_000)


def test_return_visits_on_a_moved_clock(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path
) -> None:
    clock_path = tmp_path / "clock"
    clock.write_offset(clock_path, 0)
    live_server.env["PSNLAB_CLOCK_FILE"] = str(clock_path)
    code, late = live_server.create_study(PROTOCOL, 2)
    url = live_server.db_url  # type: ignore[attr-defined]
    with db.session_scope(url) as s:  # an experimenter whose password is their own already
        repo.create_experimenter(s, "lead", hash_password("lead-password-42"), "experimenter")
        repo.log_event(s, "experimenter:lead", "account.password_changed")
    live_server.start()
    base = live_server.base
    errors: list[str] = []

    # -- session 1; the link says when to come back ----------------------------------------------
    page = browser.new_page(viewport={"width": 960, "height": 700}, timezone_id="Europe/Berlin")
    page.on("pageerror", lambda e: errors.append(str(e)))
    _session_1(page, f"{base}/p/{code}", artifacts)
    expect(page.locator("#h-session")).to_have_text("Day 2 · session 2 of 2")
    expect(page.locator("#session-done")).to_contain_text(re.compile(r"Day 1 is done.*[0-9A-F]{8}"))
    expect(page.locator("#session-waiting")).to_be_visible()
    expect(page.locator("#session-zone")).to_have_text("Europe/Berlin")  # their own zone
    expect(page.locator("#session-countdown")).to_contain_text("It opens in 1 day")
    opens_text = page.locator("#session-opens").inner_text()
    state = page.evaluate("window.psn.state.session")
    shown = page.evaluate(
        "iso => new Intl.DateTimeFormat(undefined, {weekday: 'long', day: 'numeric', "
        "month: 'long', year: 'numeric', hour: '2-digit', minute: '2-digit'})"
        ".format(new Date(iso))",
        state["opens_at"],
    )
    assert opens_text == shown  # the server's UTC instant, in the participant's zone
    ics = page.request.get(base + page.locator("#session-ics").get_attribute("href"))
    assert ics.ok and "BEGIN:VEVENT" in ics.text() and f"/p/{code}" in ics.text()
    expect(page.locator("#reminder-form")).to_be_visible()
    page.get_by_label("E-mail me a reminder when it opens (optional)").fill("ann@example.org")
    page.get_by_role("button", name="Remind me").click()
    expect(page.locator("#reminder-note")).to_contain_text("kept apart from your study data")
    shot(page, artifacts, "1-come-back")

    # a reload (or another device) shows the same
    page.reload()
    expect(page.locator("#session-waiting")).to_be_visible(timeout=20_000)
    expect(page.locator("#session-start")).to_be_hidden()

    # the second participant finishes session 1 too (at about the same time), in a page of
    # its own that it then closes (one page drives at a time: a background page's view is
    # not drawn, and an undrawn view holds the trial)
    other = browser.new_page(viewport={"width": 960, "height": 700})
    other.on("pageerror", lambda e: errors.append(str(e)))
    _session_1(other, f"{base}/p/{late}", artifacts)
    other.close()

    # -- the clock a day and an hour on: the same link starts session 2 --------------------------
    clock.write_offset(clock_path, 25 * H)
    page.bring_to_front()
    page.goto(f"{base}/p/{code}")
    expect(page.locator("#session-open")).to_be_visible(timeout=20_000)
    expect(page.locator("#session-text")).to_contain_text("Welcome back for day 2.")
    expect(page.locator("#progress")).to_contain_text("Day 2 (session 2 of 2)")
    shot(page, artifacts, "2-window-open")
    page.get_by_role("button", name="Start Day 2").click()
    expect(page.locator("#h-controls")).to_be_visible(timeout=20_000)
    for key in ("ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown"):
        page.keyboard.down(key)
        page.wait_for_timeout(600)
        page.keyboard.up(key)
    page.locator("#controls-next").click()
    expect(page.locator("#h-trial")).to_contain_text("Trial 2 of 3 — Warm-up 1 of 1")
    expect(page.locator("#trial-text")).to_contain_text("warm-up")
    shot(page, artifacts, "3-session-2-warm-up")
    _drive_one(page)
    expect(page.locator("#h-trial")).to_contain_text("Trial 3 of 3 — Evaluation")
    _drive_one(page)
    expect(page.locator("#completion-code")).to_have_text(
        re.compile(r"^[0-9A-F]{8}$"), timeout=20_000
    )
    shot(page, artifacts, "4-done")
    page.close()

    # the experimenter's day: the second participant is due, with a reminder to copy
    admin = browser.new_page(viewport={"width": 1300, "height": 900})
    admin.on("pageerror", lambda e: errors.append(str(e)))
    admin.goto(base + "/admin/login?next=/admin/studies/1")
    admin.get_by_label("Username").fill("lead")
    admin.get_by_label("Password").fill("lead-password-42")
    admin.get_by_role("button", name="Log in").click()
    due = admin.locator("#sessions-day tbody tr[data-category=due]")
    expect(due).to_have_count(1, timeout=20_000)
    due.locator("summary").click()
    expect(due.locator("textarea")).to_contain_text("session 2 of 2")
    expect(due.locator("textarea")).to_contain_text(f"/p/{late}")
    shot(admin, artifacts, "5-dashboard-due")

    # -- four days on: the other participant's window (24 h to 72 h) has passed ----------------
    clock.write_offset(clock_path, 25 * H + 73 * H)
    other = browser.new_page(viewport={"width": 960, "height": 700})
    other.on("pageerror", lambda e: errors.append(str(e)))
    other.goto(f"{base}/p/{late}")
    expect(other.locator("#session-missed")).to_be_visible(timeout=20_000)
    expect(other.locator("#session-missed-text")).to_contain_text("The time for Day 2 ended on")
    expect(other.locator("#session-start")).to_be_hidden()
    shot(other, artifacts, "6-missed")

    admin.bring_to_front()
    admin.reload()
    missed = admin.locator("#sessions-day tbody tr[data-category=missed]")
    expect(missed).to_have_count(1, timeout=20_000)
    expect(missed.locator("td").nth(3)).to_have_text("missed")
    expect(admin.locator("#day-counts")).to_contain_text("1 missed")
    shot(admin, artifacts, "7-dashboard-missed")
    admin.locator("#f-status").select_option("missed")
    expect(admin.locator("#participants tbody tr")).to_have_count(1)
    assert not errors, errors

    with sa.create_engine(url).connect() as c:
        rows = c.execute(
            sa.text(
                "select p.code, s.number, s.status from participant_sessions s "
                "join participants p on p.id = s.participant_id order by p.id, s.number"
            )
        ).all()
        assert [(r.code, r.number, r.status) for r in rows] == [
            (code, 1, "completed"),
            (code, 2, "completed"),
            (late, 1, "completed"),
            (late, 2, "missed"),
        ]
        statuses = dict(c.execute(sa.text("select code, status from participants")).all())
        assert statuses == {code: "completed", late: "missed"}
        # the address went once no session was left to remind of
        assert c.execute(sa.text("select count(*) from contact_addresses")).scalar() == 0
