"""The page before the study proper, in a real browser: the system check (screening out a
throttled renderer the protocol cannot accept, letting a slow one go on flagged), protocol texts
as safe paragraphs (a hostile protocol injects nothing), and the kind words of a taken-over
tab."""

from __future__ import annotations

import re
from pathlib import Path

import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.testing.harness import LiveServer
from tests.browser.support import wait_until

HOSTILE = """name: Hostile texts
task: racing
conditions: [none]
show_nudge_target: true
texts:
  consent: |
    Welcome to **the study**. This sentence is wrapped
    over two lines of YAML, and *this* is in italics.

    <img src=x onerror="window.pwned = 1"><script>window.pwned = 2</script>
    - first point with a [safe link](https://example.org/info)
    - second point with a [bad link](javascript:window.pwned=3)

    1. numbered <b onclick="window.pwned=4">not bold</b>
  instructions: Drive *carefully*.
phases:
  - {name: baseline, trials: 1, assistance: none}
trial: {time_limit_s: 6, countdown_s: 1}
system_check: {min_fps: 1, max_rtt_ms: 5000, min_width: 800, min_height: 450, render_s: 1}
"""


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"syscheck-{name}.png"))


def test_a_throttled_renderer_is_screened_out_kindly(
    browser: Browser, live_server: LiveServer, artifacts: Path
) -> None:
    """tests/data/screening_racing.yaml asks for 90 frames a second and `below: exclude`; the
    browser's main thread is slowed six-fold (CDP CPU throttling) and it renders in software,
    its frames capped at 60 a second: it cannot pass."""
    code = live_server.create_study("tests/data/screening_racing.yaml", 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    cdp = page.context.new_cdp_session(page)
    cdp.send("Emulation.setCPUThrottlingRate", {"rate": 6})
    page.goto(f"{live_server.base}/p/{code}")
    wait_until(page, "document.querySelector('canvas.psn-render-test') !== null", 30_000)
    expect(page.locator("#check-overlay")).to_be_visible()
    shot(page, artifacts, "1-render-test")
    expect(page.locator("#h-screenout")).to_be_visible(timeout=60_000)
    expect(page.locator("#h-screenout")).to_have_text("Thank you for your interest")
    expect(page.locator("#screenout-reasons li").first).to_contain_text(
        re.compile(r"the 3D test drew about \d+ frames a second; this study asks for 90")
    )
    expect(page.locator("#screenout-code")).to_have_text(re.compile(r"^S[0-9A-F]{8}$"))
    expect(page.locator("canvas.psn-render-test")).to_have_count(0)  # the test scene is gone
    shot(page, artifacts, "2-screened-out")
    report = page.evaluate("window.psn.systemCheck")
    assert report["webgl"] and report["fps_median"] < 90 and report["frames"] > 0
    assert report["rtt_n"] == 5 and report["rtt_ms"] is not None  # the WebSocket answered
    assert (report["window_w"], report["window_h"]) == (960, 600)
    code_shown = page.locator("#screenout-code").inner_text()

    page.reload()  # the outcome stays: no second try at the check
    expect(page.locator("#h-screenout")).to_be_visible(timeout=30_000)
    expect(page.locator("#screenout-code")).to_have_text(code_shown)
    with sa.create_engine(live_server.db_url).connect() as c:
        status, excluded, why = c.execute(
            sa.text("select status, excluded, exclusion_reason from participants")
        ).one()
        actions = (
            c.execute(
                sa.text("select action from events where participant_id is not null order by id")
            )
            .scalars()
            .all()
        )
    assert status == "excluded" and excluded
    assert why.startswith("system check: fps ")
    assert actions.count("system_check.done") == 1 and "participant.screened_out" in actions
    assert "step.consent.done" not in actions


def test_texts_render_as_safe_paragraphs_and_a_taken_over_tab_is_reassured(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path
) -> None:
    (tmp_path / "hostile.yaml").write_text(HOSTILE)
    code = live_server.create_study(str(tmp_path / "hostile.yaml"), 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 700})
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    page.goto(f"{live_server.base}/p/{code}")
    expect(page.locator("#h-consent")).to_be_visible()
    text = page.locator("#consent-text")
    # paragraphs (wrapped lines joined), bold, italics, lists; http(s) links only
    expect(text.locator("p").first).to_have_text(
        "Welcome to the study. This sentence is wrapped over two lines of YAML, and this is "
        "in italics."
    )
    expect(text.locator("strong")).to_have_text("the study")
    expect(text.locator("em")).to_have_text("this")
    expect(text.locator("ul > li")).to_have_count(2)
    expect(text.locator("ol > li")).to_have_count(1)
    links = text.locator("a")
    expect(links).to_have_count(1)
    expect(links).to_have_attribute("href", "https://example.org/info")
    expect(links).to_have_attribute("rel", "noopener noreferrer")
    # the hostile parts are shown as the text they are, and nothing of them runs
    expect(text.locator("img, script, b, [onclick], [onerror]")).to_have_count(0)
    expect(text).to_contain_text('<img src=x onerror="window.pwned = 1">')
    expect(text).to_contain_text("[bad link](javascript:window.pwned=3)")
    expect(text.locator("ol > li")).to_have_text(
        'numbered <b onclick="window.pwned=4">not bold</b>'
    )
    # the check passes here (thresholds a software renderer meets), and says so
    expect(page.locator("#check-status")).to_have_text(
        "Your computer is ready for this study.", timeout=60_000
    )
    shot(page, artifacts, "3-hostile-consent")
    text.locator("ol > li").click()  # clicking the injected markup does nothing either
    assert page.evaluate("window.pwned") is None and not dialogs

    page.get_by_label("I have read this and agree").check()
    page.locator("#consent-next").click()
    expect(page.locator("#h-instr")).to_be_visible()
    expect(page.locator("#instructions-text em")).to_have_text("carefully")
    expect(page.locator("#nudge-note")).to_be_visible()  # show_nudge_target: the pole explained
    expect(page.locator("#nudge-note")).to_contain_text("green pole")
    shot(page, artifacts, "4-instructions-pole")

    other = browser.new_page(viewport={"width": 960, "height": 700})
    other.goto(f"{live_server.base}/p/{code}")
    expect(other.locator("#h-instr")).to_be_visible()
    expect(page.locator("#h-debrief")).to_have_text(
        "The study continues in your other tab", timeout=30_000
    )
    expect(page.locator("#debrief-text")).to_contain_text("nothing is lost")
    shot(page, artifacts, "5-taken-over")
    with sa.create_engine(live_server.db_url).connect() as c:
        action = c.execute(
            sa.text("select payload from events where action = 'system_check.done'")
        ).scalar()
    assert '"action": "passed"' in action or '"action":"passed"' in action
