"""Panel participants in a real browser: a Prolific-style open link through the whole study,
NASA-TLX included, to the completion redirect; and a withdrawal in the middle of a trial."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pandas as pd
import pytest
import sqlalchemy as sa
from playwright.sync_api import Browser, Page, Route, expect

import analysis
from server.storage import export
from server.testing.harness import LiveServer
from tests.browser.support import wait_until
from tests.browser.test_participant import consent_to_controls, drive_until_trial_ends

PROTOCOL = Path("tests/data/panel_racing.yaml")
PID, STUDY, SESSION = "5f1a2b3c4d5e6f7a8b9c0d1e", "60aa11bb22cc33dd44ee55ff", "sessA1"
PANEL = "https://app.prolific.com/"
TLX = {
    "tlx_mental": 70,
    "tlx_physical": 20,
    "tlx_temporal": 55,
    "tlx_performance": 35,
    "tlx_effort": 80,
    "tlx_frustration": 10,
}


def shot(page: Page, artifacts: Path, name: str) -> None:
    page.screenshot(path=str(artifacts / f"panel-{name}.png"))


def _panel(page: Page, seen: list[str]) -> None:
    """Prolific stands in: its completion page answered here, so the redirect is observed
    without the network."""

    def answer(route: Route) -> None:
        seen.append(route.request.url)
        route.fulfill(
            status=200,
            content_type="text/html",
            body="<!doctype html><title>Prolific</title><h1>Submission received</h1>",
        )

    page.route(f"{PANEL}**", answer)


def _open_link(server: LiveServer, protocol: Path) -> str:
    server.create_study(str(protocol), 0)
    with sa.create_engine(server.db_url).connect() as c:
        token = c.execute(sa.text("select link_token from studies")).scalar()
    assert token
    return f"{server.base}/s/{token}?PROLIFIC_PID={PID}&STUDY_ID={STUDY}&SESSION_ID={SESSION}"


def test_a_prolific_link_runs_to_the_completion_redirect(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path
) -> None:
    link = _open_link(live_server, PROTOCOL)
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    seen: list[str] = []
    _panel(page, seen)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(link)
    assert re.fullmatch(rf"{re.escape(live_server.base)}/p/[A-Za-z0-9_-]+", page.url), page.url
    code = page.url.rsplit("/", 1)[1]
    expect(page.locator("#withdraw-open")).to_be_visible()  # on every step
    consent_to_controls(page, artifacts)
    for k in (1, 2):
        expect(page.locator("#h-trial")).to_contain_text(f"Trial {k} of 2")
        page.locator("#trial-start").click()
        expect(page.locator("#drive")).to_be_visible(timeout=60000)
        expect(page.locator("#hud-withdraw")).to_be_visible()
        page.keyboard.down("ArrowUp")
        drive_until_trial_ends(page)
    expect(page.locator("#h-q")).to_be_visible(timeout=15000)
    expect(page.locator(".tlx-scale")).to_have_count(6)
    expect(page.get_by_text("Perfect", exact=True)).to_be_visible()
    for sid, v in list(TLX.items())[:-1]:  # one scale left unmarked: the server says which
        page.locator(f"input[name={sid}][value='{v}']").check()
    page.locator("#q-submit").click()
    expect(page.locator("#q-error")).to_contain_text("Frustration: please mark the scale")
    page.locator(f"input[name=tlx_frustration][value='{TLX['tlx_frustration']}']").check()
    page.locator("#questionnaire").scroll_into_view_if_needed()
    shot(page, artifacts, "1-tlx")
    page.locator("#q-submit").click()
    expect(page.locator("#completion-code")).to_have_text(re.compile(r"^[0-9A-F]{8}$"))
    completion = page.locator("#completion-code").inner_text()
    expect(page.locator("#panel-return")).to_contain_text("Returning you to Prolific")
    shot(page, artifacts, "2-debrief-returning")
    page.wait_for_url(f"{PANEL}**", timeout=20000)  # the page sends them back by itself
    parts = urlsplit(page.url)
    assert parts.path == "/submissions/complete"
    assert parse_qs(parts.query) == {"cc": ["C1TEST"], "code": [completion]}
    assert seen == [page.url]
    expect(page.get_by_role("heading")).to_have_text("Submission received")
    assert not errors, errors

    out = tmp_path / "export"
    export.export_study(live_server.db_url, 1, out)
    parts_df = pd.read_csv(out / "participants.csv")
    row = parts_df.set_index("code").loc[code]
    assert row["panel"] == "prolific" and row["panel_pid"] == PID
    assert row["status"] == "completed" and row["completion_code"] == completion
    assert '"SESSION_ID": "sessA1"' in row["panel_params"] and STUDY in row["panel_params"]
    answers = pd.read_csv(out / "answers.csv")
    assert dict(zip(answers["item_id"], answers["value_num"], strict=True)) == {
        k: float(v) for k, v in TLX.items()
    }
    data = analysis.load(out)
    assert data.participants["tlx_raw_tlx"].item() == pytest.approx(sum(TLX.values()) / 6)
    # the identifiers went to the database, not to the server's log
    log = (live_server.log_path).read_text()
    assert PID not in log and SESSION not in log


@pytest.mark.parametrize("rule", ["keep", "delete"])
def test_withdrawing_in_the_middle_of_a_trial(
    browser: Browser, live_server: LiveServer, artifacts: Path, tmp_path: Path, rule: str
) -> None:
    protocol = tmp_path / "panel.yaml"
    protocol.write_text(
        PROTOCOL.read_text()
        .replace("withdrawal: {data: keep}", f"withdrawal: {{data: {rule}}}")
        .replace("time_limit_s: 6,", "time_limit_s: 120,")  # withdrawn long before its end
    )
    link = _open_link(live_server, protocol)
    live_server.start()
    page = browser.new_page(viewport={"width": 960, "height": 600})
    seen: list[str] = []
    _panel(page, seen)
    page.goto(link + "&dpr=0.5")  # dpr: the page's own parameter survives the redirect
    assert page.url.endswith("?dpr=0.5") and PID not in page.url
    consent_to_controls(page, artifacts)
    page.locator("#trial-start").click()
    expect(page.locator("#drive")).to_be_visible(timeout=60000)
    page.keyboard.down("ArrowUp")
    wait_until(
        page,
        "window.psn.status && window.psn.status.phase === 'driving' && window.psn.status.t > 1",
        timeout=30000,
    )
    page.keyboard.up("ArrowUp")

    # the confirmation holds the trial; "Continue the study" takes it up again
    page.locator("#hud-withdraw").click()
    expect(page.locator("#withdraw-dialog")).to_be_visible()
    expect(page.locator("#withdraw-data")).to_contain_text(
        "deleted" if rule == "delete" else "kept"
    )
    wait_until(page, "window.psn.status.phase === 'paused'", timeout=15000)
    held_t = page.evaluate("window.psn.status.t")
    shot(page, artifacts, f"3-withdraw-confirm-{rule}")
    page.locator("#withdraw-cancel").click()
    expect(page.locator("#withdraw-dialog")).to_be_hidden()
    wait_until(page, "window.psn.status.phase === 'driving'", timeout=15000)
    assert page.evaluate("window.psn.status.t") >= held_t - 0.05  # resumed, not restarted

    page.locator("#hud-withdraw").click()
    page.locator("#withdraw-confirm").click()
    expect(page.locator("#h-withdrawn")).to_be_visible(timeout=20000)
    expect(page.locator("#withdrawn-text")).to_contain_text("Thank you")
    expect(page.locator("#withdrawn-return-link")).to_have_attribute(
        "href", f"{PANEL}submissions/complete?cc=RETURNED"
    )
    expect(page.locator("#drive")).to_be_hidden()
    expect(page.locator("#withdraw-open")).to_be_hidden()
    shot(page, artifacts, f"4-withdrawn-{rule}")
    page.reload()  # the link keeps showing the end, not the study
    expect(page.locator("#h-withdrawn")).to_be_visible()

    eng = sa.create_engine(live_server.db_url)
    with eng.connect() as c:
        p = c.execute(sa.text("select id, status, withdrawn_at, panel_pid from participants")).one()
        assert p.status == "withdrawn" and p.withdrawn_at is not None
        # delete: the identifier itself is gone, a keyed hash finds the end again
        assert p.panel_pid == PID if rule == "keep" else p.panel_pid.startswith("withdrawn:")
        actions = c.execute(
            sa.text("select action, payload from events where participant_id = :p order by id"),
            {"p": p.id},
        ).all()
        names = [a.action for a in actions]
        assert "participant.withdrawn" in names
        trials = c.execute(sa.text("select id, status, end_reason from trials")).all()
        samples = c.execute(sa.text("select count(*) from samples")).scalar()
        if rule == "keep":  # the trial ended through the live abort path, its data kept
            assert [(t.status, t.end_reason) for t in trials] == [("interrupted", "withdrawn")]
            assert samples > 60 and "trial.started" in names
            ended = [a for a in names if a == "trial.interrupted"]
            assert ended == ["trial.interrupted"]
        else:
            assert trials == [] and samples == 0
            # their own events go too: the audit keeps the tombstone (docs/reliability.md)
            assert names == ["participant.withdrawn", "participant.withdrawal_data_deleted"]
    assert seen == []  # nobody was sent to the panel: the return link is theirs to follow
