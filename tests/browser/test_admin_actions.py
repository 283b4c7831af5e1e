"""The dashboard's creating buttons in a real browser: a double click on "Generate links" makes
one batch, a new account appears in the accounts table without a reload, and a participant
whose trial is running is "driving now" in the participant table."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import sqlalchemy as sa
from playwright.sync_api import Browser, expect

from server.security import hash_password
from server.storage import db, repo
from server.study.protocol import parse_protocol
from tests.support.live_server import LiveServer
from tests.support.scripted import Scripted

T = 60_000  # ms: generous, the machine is shared
PASSWORD = "lead-password-42"
PROTOCOL = """# A test protocol: one 10-second trial.
name: Buttons test
task: racing
conditions: [none]
texts:
  consent: Test consent.
  instructions: Test instructions.
phases:
  - {name: baseline, trials: 1, assistance: none}
trial: {time_limit_s: 10, countdown_s: 1, reconnect_grace_s: 30}
"""


def count(url: str, sql: str) -> int:
    with sa.create_engine(url).connect() as c:
        return int(c.execute(sa.text(sql)).scalar())


def test_double_clicks_new_accounts_and_driving_now(
    browser: Browser, live_server: LiveServer, tmp_path: Path
) -> None:
    url = live_server.db_url
    db.upgrade(url)
    with db.session_scope(url) as s:
        repo.create_experimenter(s, "lead", hash_password(PASSWORD), "admin")
        repo.log_event(s, "experimenter:lead", "account.password_changed")
        sid = repo.create_study(s, parse_protocol(PROTOCOL, "buttons.yaml"), PROTOCOL).id
    live_server.start()
    base = live_server.base
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(base + "/admin")
    page.get_by_label("Username").fill("lead")
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Studies")).to_be_visible(timeout=T)

    # -- "Generate links", double-clicked, then clicked three times in one go: one batch each --
    page.goto(f"{base}/admin/studies/{sid}")
    expect(page.locator("#live-state")).to_have_text("live", timeout=T)
    page.get_by_label("Number of new single-use links").fill("3")
    page.get_by_role("button", name="Generate links").dblclick()
    expect(page.locator("#new-links li")).to_have_count(3, timeout=T)
    expect(page.locator("#participants tbody tr")).to_have_count(3, timeout=T)
    page.wait_for_timeout(1500)  # a second batch would have arrived by now
    assert count(url, "select count(*) from participants") == 3
    page.evaluate(
        "() => { const b = document.querySelector('#links-form button');"
        " b.click(); b.click(); b.click(); }"
    )
    expect(page.locator("#participants tbody tr")).to_have_count(6, timeout=T)
    page.wait_for_timeout(1500)
    assert count(url, "select count(*) from participants") == 6
    expect(page.locator("#new-links li")).to_have_count(3)
    expect(page.get_by_role("button", name="Generate links")).to_be_enabled()

    # -- a participant driving is seen now, not "23 s ago" ------------------------------------
    with sa.create_engine(url).connect() as c:
        pid, code = c.execute(sa.text("select id, code from participants order by id")).first()
    sp = Scripted(base, code)
    sp.to_first_trial()
    seen = page.locator(f"#p-{pid} td.seen")
    driver = threading.Thread(
        target=lambda: asyncio.run(sp.drive(60, throttle=0.5, until_end=True, start=False)),
        daemon=True,
    )
    driver.start()
    sp.start_trial()
    expect(seen).to_have_text("driving now", timeout=T)
    page.wait_for_timeout(6000)  # past the table's 5-second "last seen" refresh
    if not any(m["type"] == "trial_end" for m in sp.messages):
        expect(seen).to_have_text("driving now")
    driver.join(60)
    assert any(m["type"] == "trial_end" for m in sp.messages)
    expect(seen).not_to_have_text("driving now", timeout=T)

    # -- a new account shows in the table at once (and a double click makes one) --------------
    page.goto(base + "/admin/accounts")
    page.get_by_label("Username").fill("newbie")
    page.get_by_label("Role").select_option("analyst")
    page.get_by_role("button", name="Create").dblclick()
    expect(page.locator("#acct-result")).to_contain_text("One-time password", timeout=T)
    expect(page.locator("#accounts tbody")).to_contain_text("newbie", timeout=T)
    expect(page.locator("#accounts tbody tr")).to_have_count(2)
    assert count(url, "select count(*) from experimenters where username = 'newbie'") == 1
    page.locator("#accounts tbody tr", has_text="newbie").get_by_role(
        "button", name="Deactivate"
    ).click()
    expect(page.locator("#accounts tbody tr", has_text="newbie")).to_contain_text(
        "Activate", timeout=T
    )
    assert not errors, errors
