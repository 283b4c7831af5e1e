"""A participant, in a real browser, from the link to the completion code."""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import signal
import time
from pathlib import Path

import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.testing.harness import LiveServer
from tests.browser.support import wait_until
from tests.support.workers import worker_pids

PROTOCOL = "tests/data/short_racing.yaml"
HOLDS_PROTOCOL = "tests/data/holds_racing.yaml"  # its trials are 10 s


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
    # the page asks the server where the participant stands; on a loaded machine that can
    # take longer than Playwright's default 5 s
    expect(page.locator("#h-consent")).to_be_visible(timeout=20_000)
    # the system check has run (default thresholds: a software renderer is only flagged)
    expect(page.locator("#check-status")).to_have_text(
        re.compile("ready|recommends"), timeout=60_000
    )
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


def test_participant_completes_the_study(
    browser: Browser, live_server: LiveServer, artifacts: Path
) -> None:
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
        expect(page.locator("#drive")).to_be_visible(timeout=60000)
        page.keyboard.down("ArrowUp")
        page.wait_for_timeout(2500)
        shot(page, artifacts, f"5-trial{k}-driving")
        drive_until_trial_ends(page)
    expect(page.locator("#h-q")).to_be_visible(timeout=15000)
    expect(page.locator("#last-feedback")).to_contain_text("collision")
    shot(page, artifacts, "6-questionnaire")
    page.locator("#q-submit").click()  # nothing answered: the server says what is missing
    # the error names the question as shown, not its id
    expect(page.locator("#q-error")).to_contain_text("“I feel confident.”: an answer is required")
    page.locator("input[name=confidence][value='4']").check()
    page.locator("textarea[name=learned]").fill("Brake before the corner.")
    page.locator("#q-submit").click()
    expect(page.locator("#completion-code")).to_have_text(re.compile(r"^[0-9A-F]{8}$"))
    shot(page, artifacts, "7-debrief")
    assert not [e for e in errors if "422" not in e], errors

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        trials = c.execute(
            sa.text("select id, status, phase, assistance from trials order by seq")
        ).all()
        assert [t.status for t in trials] == ["completed", "completed"]
        assert trials[0].assistance == "none" and trials[1].phase == "practice"
        for t in trials:
            n, first, last = c.execute(
                sa.text("select count(*), min(tick), max(tick) from samples where trial_id=:i"),
                {"i": t.id},
            ).one()
            assert n == 360 and (first, last) == (1, 360)  # 6 s at 60 Hz, every tick
            moving = c.execute(
                sa.text("select max(throttle_raw), max(vx) from samples where trial_id=:i"),
                {"i": t.id},
            ).one()
            assert moving[0] == 1.0 and moving[1] > 3.0  # the key presses drove the car
        answers = dict(
            c.execute(
                sa.text(
                    "select item_id, coalesce(value_text, cast(value_num as text)) "
                    "from questionnaire_responses"
                )
            ).all()
        )
        assert answers["learned"] == "Brake before the corner."
        assert float(answers["confidence"]) == 4.0
        status = c.execute(sa.text("select status from participants")).scalar()
        assert status == "completed"


def test_unknown_link_gets_a_plain_404(
    browser: Browser, live_server: LiveServer, artifacts: Path
) -> None:
    live_server.create_study(PROTOCOL, 0)
    live_server.start()
    page = browser.new_page()
    resp = page.goto(f"{live_server.base}/p/not-a-real-code")
    assert resp is not None and resp.status == 404
    expect(page.get_by_role("heading")).to_have_text("This link is not valid")
    shot(page, artifacts, "404")


def test_reload_in_the_middle_of_a_trial_resumes(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path
) -> None:
    """A reload pauses the trial while nobody drives; the page comes back to the same trial,
    which resumes where it was, once the view shows it again and after a countdown with the car
    frozen: nothing completed is lost or repeated."""
    # 12 s trials: however long the reload takes on a loaded machine before the server sees
    # the page go (the trial runs on meanwhile), seconds of driving are left after the resume
    protocol = tmp_path / "reload.yaml"
    protocol.write_text(Path(PROTOCOL).read_text().replace("time_limit_s: 6,", "time_limit_s: 12,"))
    code = live_server.create_study(str(protocol), 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    page.goto(f"{live_server.base}/p/{code}")
    consent_to_controls(page, artifacts)
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=60000)
    page.keyboard.down("ArrowUp")
    wait_until(page, "window.psn.status && window.psn.status.t > 2", timeout=20000)
    t_before = page.evaluate("window.psn.status.t")
    page.reload()
    expect(page.locator("#drive")).to_be_visible(timeout=60000)  # back in the same trial
    wait_until(page, "window.psn.status && window.psn.status.phase === 'countdown'", timeout=30000)
    shot(page, artifacts, "8-after-reload-countdown")
    wait_until(page, "window.psn.status && window.psn.status.phase === 'driving'", timeout=20000)
    phases = page.evaluate("window.psn.phases")
    t_after = page.evaluate("window.psn.status.t")
    assert t_after >= t_before - 0.5  # resumed, not restarted
    # after the reload: held (until the view shows poses), 3-2-1 frozen, then driving on
    names = [p["phase"] for p in phases]
    first = names.index("driving")
    assert names[first - 1] == "countdown", phases
    held = phases[:first]
    assert len({p["tick"] for p in held}) == 1 and held[0]["tick"] > 0, phases
    assert abs(held[0]["t"] - t_before) < 2.0  # the trial stopped when the page left
    shot(page, artifacts, "8-after-reload")
    page.keyboard.down("ArrowUp")
    drive_until_trial_ends(page)
    expect(page.locator("#h-trial")).to_contain_text("Trial 2 of 2", timeout=15000)

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        trials = c.execute(sa.text("select id, status, seq from trials order by id")).all()
        assert [(t.status, t.seq) for t in trials] == [("completed", 0)]
        ticks = (
            c.execute(
                sa.text("select tick from samples where trial_id=:i order by tick"),
                {"i": trials[0].id},
            )
            .scalars()
            .all()
        )
        assert ticks == list(range(1, 721))  # every tick once, none lost, none twice
        actions = c.execute(sa.text("select action from events order by id")).scalars().all()
        assert actions.count("trial.started") == 1 and "trial.completed" in actions
        assert actions.count("trial.countdown") == actions.count("trial.resumed") >= 2


VISIBILITY = """(state) => {
  Object.defineProperty(document, "visibilityState", {configurable: true, get: () => state});
  document.dispatchEvent(new Event("visibilitychange"));
}"""


def test_hidden_or_frozen_tab_pauses_and_resumes_with_a_countdown(
    browser: Browser, live_server: LiveServer, artifacts: Path
) -> None:
    """The tab is hidden (the page says so at once), then its thread hangs for 3 s (a frozen
    tab: its keys may be stuck, the control worker still sends them): both hold the trial,
    and each resume counts down with the car frozen."""
    code = live_server.create_study(HOLDS_PROTOCOL, 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    # a quarter of the pixels: software WebGL must not stall the page's thread for long here
    page.goto(f"{live_server.base}/p/{code}?dpr=0.5")
    consent_to_controls(page, artifacts)
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=60000)
    page.keyboard.down("ArrowUp")
    wait_until(page, "window.psn.status && window.psn.status.t > 1.5", timeout=30000)

    page.evaluate(VISIBILITY, "hidden")
    hidden_t = page.evaluate("window.psn.status.t")
    wait_until(page, "window.psn.status.phase === 'paused'", timeout=15000)
    expect(page.locator("#countdown")).to_have_text("Paused")
    shot(page, artifacts, "9-hidden-paused")
    paused = page.evaluate("window.psn.status")
    assert "hidden" in paused["holds"] and paused["t"] >= hidden_t  # held, not rewound
    seen = page.evaluate("window.psn.phases.length")
    page.evaluate(VISIBILITY, "visible")
    # the page's record of each phase change, not a snapshot: a 1 s countdown can pass between
    # two polls of a page whose thread software WebGL keeps busy
    countdown = f"window.psn.phases.slice({seen}).find((p) => p.phase === 'countdown')"
    try:
        wait_until(page, f"!!({countdown})", timeout=30000)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; phases: {page.evaluate('window.psn.phases')}") from exc
    counting = page.evaluate(countdown)
    assert counting["tick"] == paused["tick"]  # frozen: the clock did not move
    wait_until(page, "window.psn.status.phase === 'driving'", timeout=10000)

    t_freeze = page.evaluate("window.psn.status.t")  # at once: 2 s of hang must fit in 10 s
    # (CDP's Page.setWebLifecycleState freezes nothing in headless chromium: timers go on)
    page.evaluate(
        "setTimeout(() => { window.hungAt = Date.now(); const end = Date.now() + 3000;"
        " while (Date.now() < end); })"
    )
    try:
        wait_until(
            page,
            "window.psn.status.phase === 'driving' && "
            "window.psn.phases.some((p) => p.holds.includes('unresponsive'))",
            timeout=20000,
        )
    except AssertionError as exc:
        state = page.evaluate("[window.hungAt, window.psn.status, window.psn.phases]")
        raise AssertionError(f"{exc}; t_freeze {t_freeze}; hungAt, status, phases {state}") from exc
    hung_at = page.evaluate("window.hungAt") / 1000
    drive_until_trial_ends(page)
    expect(page.locator("#h-trial")).to_contain_text("Trial 2 of 2", timeout=15000)

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        tid = c.execute(sa.text("select id from trials")).scalar()
        ticks = (
            c.execute(
                sa.text("select tick from samples where trial_id=:i order by tick"), {"i": tid}
            )
            .scalars()
            .all()
        )
        events = c.execute(
            sa.text(
                "select at, payload from events where trial_id=:i "
                "and action = 'trial.paused' order by id"
            ),
            {"i": tid},
        ).all()
    assert ticks == list(range(1, 601))
    paused = [
        (
            (dt.datetime.fromisoformat(at) if isinstance(at, str) else at)
            .replace(tzinfo=dt.UTC)
            .timestamp(),
            json.loads(p) if isinstance(p, str) else p,
        )
        for at, p in events
    ]
    reasons = [p["reasons"] for _, p in paused]
    assert ["hidden"] in reasons and ["unresponsive"] in reasons, reasons
    at, hung = next(
        (at, p) for at, p in paused if p["reasons"] == ["unresponsive"] and p["t"] >= t_freeze
    )
    # held (and logged) once its thread was silent for 2 s (+ one 250 ms heartbeat): a page
    # thread busy rendering in software here can miss a second (a whole frozen tab: 0.8 s)
    assert at - hung_at < 2.5


def test_a_lost_worker_is_told_kindly_and_the_trial_continues(
    browser: Browser, live_server: LiveServer, artifacts: Path
) -> None:
    """The participant's simulation process dies mid-trial (kill -9): the page says so and
    offers to continue; Continue runs the trial again in a new process."""
    code = live_server.create_study(PROTOCOL, 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    page.goto(f"{live_server.base}/p/{code}?dpr=0.5")
    consent_to_controls(page, artifacts)
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=60000)
    page.keyboard.down("ArrowUp")
    wait_until(page, "window.psn.status && window.psn.status.phase === 'driving'", timeout=30000)
    (victim,) = worker_pids(live_server)
    os.kill(victim, signal.SIGKILL)
    expect(page.locator("#trial-note")).to_contain_text("stopped unexpectedly", timeout=10000)
    expect(page.locator("#trial-start")).to_have_text("Continue")
    shot(page, artifacts, "10-worker-lost")
    page.keyboard.up("ArrowUp")
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=60000)
    page.keyboard.down("ArrowUp")
    drive_until_trial_ends(page)
    expect(page.locator("#h-trial")).to_contain_text("Trial 2 of 2", timeout=15000)
    assert victim not in worker_pids(live_server)
    with sa.create_engine(live_server.db_url).connect() as c:
        rows = c.execute(
            sa.text("select attempt, status, end_reason from trials order by id")
        ).all()
    assert [tuple(r) for r in rows] == [
        (1, "interrupted", "worker_lost"),
        (2, "completed", "time_limit"),
    ]
