"""A participant, in a real browser, from the link to the completion code."""

from __future__ import annotations

import re
import time
from pathlib import Path

import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.bench.harness import LiveServer

PROTOCOL = "tests/data/short_racing.yaml"


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"participant-{name}.png"))


def drive_until_trial_ends(page: Page, seconds: float = 40) -> None:
    deadline = time.monotonic() + seconds
    steer = ["ArrowLeft", "ArrowRight"]
    k = 0
    while time.monotonic() < deadline and page.locator("#drive").is_visible():
        page.keyboard.down(steer[k % 2])
        page.wait_for_timeout(150)
        page.keyboard.up(steer[k % 2])
        k += 1
    page.keyboard.up("ArrowUp")


def consent_to_controls(page: Page, artifacts: Path) -> None:
    expect(page.locator("#h-consent")).to_be_visible()
    shot(page, artifacts, "1-consent")
    page.get_by_label("I have read this and agree").check()
    page.get_by_role("button", name="Continue").click()
    expect(page.locator("#h-instr")).to_be_visible()
    shot(page, artifacts, "2-instructions")
    page.locator("#instructions-next").click()
    expect(page.locator("#h-controls")).to_be_visible()
    for key in ("ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown"):
        page.keyboard.down(key)
        page.wait_for_timeout(600)
        page.keyboard.up(key)
    shot(page, artifacts, "3-controls")
    expect(page.locator("#controls-next")).to_be_enabled()
    page.locator("#controls-next").click()


def test_participant_completes_the_study(browser: Browser, live_server: LiveServer,
                                         artifacts: Path) -> None:
    code = live_server.create_study(PROTOCOL, 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(f"{live_server.base}/p/{code}")
    consent_to_controls(page, artifacts)

    for k in (1, 2):
        expect(page.locator("#h-trial")).to_contain_text(f"Trial {k} of 2")
        shot(page, artifacts, f"4-trial{k}-before")
        page.locator("#trial-start").click()
        expect(page.locator("#drive")).to_be_visible(timeout=20000)
        page.keyboard.down("ArrowUp")
        page.wait_for_timeout(2500)
        shot(page, artifacts, f"5-trial{k}-driving")
        drive_until_trial_ends(page)
    expect(page.locator("#h-q")).to_be_visible(timeout=15000)
    expect(page.locator("#last-feedback")).to_contain_text("collision")
    shot(page, artifacts, "6-questionnaire")
    page.locator("#q-submit").click()  # nothing answered: the server says what is missing
    expect(page.locator("#q-error")).to_contain_text("confidence")
    page.locator("input[name=confidence][value='4']").check()
    page.locator("textarea[name=learned]").fill("Brake before the corner.")
    page.locator("#q-submit").click()
    expect(page.locator("#completion-code")).to_have_text(re.compile(r"^[0-9A-F]{8}$"))
    shot(page, artifacts, "7-debrief")
    assert not [e for e in errors if "422" not in e], errors

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        trials = c.execute(sa.text("select id, status, phase, assistance from trials "
                                   "order by seq")).all()
        assert [t.status for t in trials] == ["completed", "completed"]
        assert trials[0].assistance == "none" and trials[1].phase == "practice"
        for t in trials:
            n, first, last = c.execute(sa.text(
                "select count(*), min(tick), max(tick) from samples where trial_id=:i"),
                {"i": t.id}).one()
            assert n == 360 and (first, last) == (1, 360)  # 6 s at 60 Hz, every tick
            moving = c.execute(sa.text("select max(throttle_raw), max(vx) from samples "
                                       "where trial_id=:i"), {"i": t.id}).one()
            assert moving[0] == 1.0 and moving[1] > 3.0  # the key presses drove the car
        answers = dict(c.execute(sa.text(
            "select item_id, coalesce(value_text, cast(value_num as text)) "
            "from questionnaire_responses")).all())
        assert answers["learned"] == "Brake before the corner."
        assert float(answers["confidence"]) == 4.0
        status = c.execute(sa.text("select status from participants")).scalar()
        assert status == "completed"


def test_unknown_link_gets_a_plain_404(browser: Browser, live_server: LiveServer,
                                       artifacts: Path) -> None:
    live_server.create_study(PROTOCOL, 0)
    live_server.start()
    page = browser.new_page()
    resp = page.goto(f"{live_server.base}/p/not-a-real-code")
    assert resp is not None and resp.status == 404
    expect(page.get_by_role("heading")).to_have_text("This link is not valid")
    shot(page, artifacts, "404")


def test_reload_in_the_middle_of_a_trial_resumes(browser: Browser, live_server: LiveServer,
                                                 artifacts: Path) -> None:
    """A reload pauses the trial while nobody drives; the page comes back to the same trial,
    which resumes where it was: nothing completed is lost or repeated."""
    code = live_server.create_study(PROTOCOL, 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    page.goto(f"{live_server.base}/p/{code}")
    consent_to_controls(page, artifacts)
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=20000)
    page.keyboard.down("ArrowUp")
    page.wait_for_function("window.psn.status && window.psn.status.t > 2", timeout=20000)
    t_before = page.evaluate("window.psn.status.t")
    page.reload()
    expect(page.locator("#drive")).to_be_visible(timeout=20000)  # back in the same trial
    page.wait_for_function("window.psn.status && window.psn.status.phase === 'driving'",
                           timeout=20000)
    t_after = page.evaluate("window.psn.status.t")
    assert t_after >= t_before - 0.5  # resumed, not restarted
    shot(page, artifacts, "8-after-reload")
    page.keyboard.down("ArrowUp")
    drive_until_trial_ends(page)
    expect(page.locator("#h-trial")).to_contain_text("Trial 2 of 2", timeout=15000)

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        trials = c.execute(sa.text("select id, status, seq from trials order by id")).all()
        assert [(t.status, t.seq) for t in trials] == [("completed", 0)]
        ticks = c.execute(sa.text("select tick from samples where trial_id=:i order by tick"),
                          {"i": trials[0].id}).scalars().all()
        assert ticks == list(range(1, 361))  # every tick once, none lost, none twice
        actions = c.execute(sa.text("select action from events order by id")).scalars().all()
        assert actions.count("trial.started") == 1 and "trial.completed" in actions
