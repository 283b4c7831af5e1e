"""A participant with a steering wheel, in a real browser: the Gamepad API is stubbed
(`navigator.getGamepads` returns a pad whose axes and buttons the test sets), the controls check
follows it, the wheel is calibrated (steering axis and two pedal axes), a trial is driven with
it, and the server records exactly the mapped controls. Then the trial's client conditions, as
the page measured them, in the export and on the experimenter's participant page."""

from __future__ import annotations

import io
import json
import math
import re
from pathlib import Path

import pandas as pd
import sqlalchemy as sa
from playwright.sync_api import Browser, Page, expect

from server.security import hash_password
from server.storage import db, repo
from server.testing.harness import LiveServer
from tests.browser.support import wait_until

PROTOCOL = "tests/data/gamepad_racing.yaml"
# A wheel: axis 0 steers (rests at 0, -1 = full left), axes 1 and 2 are the throttle and brake
# pedals (rest at 1, pressed -1); buttons 6 and 7 are a gamepad's triggers (brake, throttle).
FAKE_PAD = """(() => {
  const button = (v) => ({ pressed: v > 0.5, touched: v > 0, value: v });
  const pad = { id: "PSN test wheel (stub)", index: 0, connected: true, mapping: "",
                timestamp: 0, axes: [0, 1, 1, 0],
                buttons: Array.from({ length: 12 }, () => button(0)) };
  window.__setPad = (axes, buttons) => {
    (axes || []).forEach((v, i) => { if (v !== null) pad.axes[i] = v; });
    Object.entries(buttons || {}).forEach(([i, v]) => { pad.buttons[+i] = button(v); });
    pad.timestamp = performance.now();
  };
  Object.defineProperty(Navigator.prototype, "getGamepads",
                        { configurable: true, value: () => [pad, null, null, null] });
})();"""


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"gamepad-{name}.png"), full_page=True)


def set_pad(
    page: Page, axes: list[float | None] | None = None, buttons: dict[int, float] | None = None
) -> None:
    page.evaluate("([a, b]) => window.__setPad(a, b)", [axes, buttons or {}])


def sent_control(page: Page, steer: float, throttle: float, brake: float) -> None:
    """Wait until the page sends this control and the server applies it (status seq)."""
    js = (
        f"(() => {{ const s = window.psn.sent.find((c) => c[2] === {steer} && "
        f"c[3] === {throttle} && c[4] === {brake}); return !!s && !!window.psn.status && "
        "window.psn.status.seq >= s[0]; })()"
    )
    wait_until(page, js, timeout=20_000)


def test_wheel_is_calibrated_and_drives_and_client_conditions_are_recorded(
    browser: Browser, live_server: LiveServer, artifacts: Path
) -> None:
    code = live_server.create_study(PROTOCOL, 1)[0]
    live_server.start()
    page = browser.new_page(viewport={"width": 1000, "height": 700})
    page.add_init_script(FAKE_PAD)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{live_server.base}/p/{code}?dpr=0.5")
    page.get_by_label("I have read this and agree").check()
    page.locator("#consent-next").click()  # enabled once the system check has run
    page.locator("#instructions-next").click()
    expect(page.locator("#h-controls")).to_be_visible()

    # uncalibrated: the standard gamepad mapping (stick x, triggers)
    expect(page.locator("#device-name")).to_have_text("gamepad: PSN test wheel (stub)")
    expect(page.locator("#calibration")).to_be_visible()
    for axes, buttons, item in (
        ([-1.0], {}, "left"),
        ([1.0], {}, "right"),
        ([0.0], {7: 1.0}, "throttle"),
        ([0.0], {7: 0.0, 6: 1.0}, "brake"),
    ):
        set_pad(page, axes, buttons)
        expect(page.locator(f"#c-{item}")).to_have_class("done")
    set_pad(page, [0.0], {6: 0.0})
    expect(page.locator("#controls-next")).to_be_enabled()

    # calibration: turn the wheel both ways, press each pedal fully once
    page.locator("#calibration summary").click()
    page.locator("#calibrate").click()
    for axes in ([-1.0, 1, 1], [1.0, 1, 1], [0.0, -1.0, 1], [0.0, 1, -1.0], [0.0, 1, 1]):
        set_pad(page, axes)
        wait_until(
            page,
            f"""(() => {{ const r = PsnInput.calibrationRanges() || [];
            const want = {axes};
            return want.every((v, i) => r[i] && r[i].min <= v && r[i].max >= v); }})()""",
        )
    expect(page.locator("#axes")).to_contain_text("axis 1: -1.00 … 1.00")
    shot(page, artifacts, "1-calibrating")
    page.locator("#calibrate-done").click()
    calib = page.evaluate("PsnInput.calibration()")
    assert (calib["steer"]["axis"], calib["throttle"]["axis"], calib["brake"]["axis"]) == (0, 1, 2)
    # half throttle pedal, wheel a quarter turn left: steer +0.5, throttle 0.5
    set_pad(page, [-0.5, 0.0, 1.0])
    expect(page.locator("#device-name")).to_have_text("wheel / gamepad (calibrated)")
    expect(page.locator("#m-throttle")).to_have_attribute("value", "0.5")
    expect(page.locator("#m-steer-l")).to_have_attribute("value", "0.5")
    shot(page, artifacts, "2-calibrated")
    page.locator("#controls-next").click()

    # the trial, driven with the wheel
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=20_000)
    wait_until(page, "window.psn.status && window.psn.status.phase === 'driving'", 30_000)
    sent_control(page, 0.5, 0.5, 0.0)
    set_pad(page, [0.25, 1.0, -1.0])  # a little right, off the throttle, full brake
    sent_control(page, -0.25, 0.0, 1.0)
    set_pad(page, [0.0, 0.0, 1.0])  # straight, half throttle
    sent_control(page, 0.0, 0.5, 0.0)
    shot(page, artifacts, "3-driving")
    expect(page.locator("#drive")).to_be_hidden(timeout=30_000)  # the 8 s trial ended
    assert not errors, errors

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        tid, client = c.execute(sa.text("select id, client from trials")).one()
        raw = set(
            c.execute(
                sa.text(
                    "select steer_raw, throttle_raw, brake_raw from samples where trial_id = :i"
                ),
                {"i": tid},
            ).all()
        )
        device = c.execute(
            sa.text("select payload from events where action = 'step.controls.done'")
        ).scalar()
    # exactly the calibrated mapping reached the simulation
    assert {(0.5, 0.5, 0.0), (-0.25, 0.0, 1.0), (0.0, 0.5, 0.0)} <= raw, sorted(raw)[:10]
    assert "wheel / gamepad (calibrated)" in device
    wait_until(page, "sessionStorage.getItem('psn-client-conditions') === null")
    with eng.connect() as c:  # the page sent its measurements at the trial's end
        client = c.execute(sa.text("select client from trials")).scalar()
    assert client is not None
    cond = client if isinstance(client, dict) else json.loads(client)
    assert cond["complete"] and cond["page_loads"] == 1
    assert cond["fps_source"] == "view" and cond["frames"] > 0 and cond["fps_median"] > 0
    assert cond["latency_source"] == "pose" and cond["latency_n"] >= 2
    assert cond["latency_ms_median"] > 0 and cond["controls_sent"] > 100
    assert (cond["window_w"], cond["window_h"]) == (1000, 700)
    assert "Chrome" in cond["user_agent"]

    # the experimenter: the participant page shows them per trial; the export has them
    with db.session_scope(live_server.db_url) as s:
        repo.create_experimenter(s, "lead", hash_password("lead-password-42"), "admin")
        repo.log_event(s, "experimenter:lead", "account.password_changed")
        pid = repo.participant_by_code(s, code).id
    admin = browser.new_page(viewport={"width": 1400, "height": 900})
    admin.goto(live_server.base + "/admin/login")
    admin.get_by_label("Username").fill("lead")
    admin.get_by_label("Password").fill("lead-password-42")
    admin.get_by_role("button", name="Log in").click()
    expect(admin.get_by_role("heading", name="Studies")).to_be_visible()
    admin.goto(f"{live_server.base}/admin/participants/{pid}")
    cell = admin.locator(f"#t-{tid} td.client")
    js = lambda v: math.floor(v + 0.5)  # noqa: E731 - toFixed(0) rounds halves up
    expect(cell).to_contain_text(f"fps {js(cond['fps_median'])} (p5 {js(cond['fps_p5'])})")
    expect(cell).to_contain_text(f"latency {js(cond['latency_ms_median'])} ms")
    expect(cell).to_contain_text("1000×700")
    # its system check too (software WebGL is usually below the default 30 fps: flagged)
    expect(admin.locator("#p-syscheck")).to_have_text(re.compile(r"^(passed|allowed)$"))
    expect(admin.locator("#summary")).to_contain_text("System check")
    shot(admin, artifacts, "4-admin-client-conditions")
    with eng.connect() as c:
        sid = c.execute(sa.text("select study_id from trials")).scalar()
    resp = admin.request.get(f"{live_server.base}/api/admin/studies/{sid}/export/trials.csv")
    assert resp.ok
    trials = pd.read_csv(io.BytesIO(resp.body()))
    row = trials.set_index("trial_id").loc[tid]
    assert row["client_fps_median"] == cond["fps_median"]
    assert row["client_latency_n"] == cond["latency_n"]
    assert row["client_window_w"] == 1000
