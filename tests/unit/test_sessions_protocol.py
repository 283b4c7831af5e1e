"""Sessions over days without a database: the protocol's `sessions:` (nested in, flat when
frozen, the one-sitting form unchanged), the steps and trial plan they make, the timing rules,
the calendar file, the clock seam and the simulated drivers' forgetting rule."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from server.learners.driver import ForgettingRates, make_driver
from server.study import clock, plan
from server.study.protocol import (
    Protocol,
    ProtocolError,
    SessionSpec,
    load_protocol,
    parse_protocol,
)
from server.study.schedule import calendar, state, window

BASE = "name: t\ntask: racing\nconditions: [none, psn]\ntexts: {consent: a, instructions: b}\n"
NESTED = (
    BASE
    + """sessions:
  - name: Day 1
    phases:
      - {name: baseline, trials: 2}
      - {name: practice, trials: 2, assistance: condition}
  - name: Day 2
    opens_after_h: 24
    window_h: 48
    phases:
      - {name: familiarisation}
      - {name: evaluation, trials: 2}
"""
)


def _refused(text: str) -> str:
    with pytest.raises(ProtocolError) as info:
        parse_protocol(text, "x.yaml")
    return str(info.value)


def test_nested_sessions_are_frozen_flat_and_read_back_the_same() -> None:
    p = parse_protocol(NESTED)
    assert [(ph.name, ph.session) for ph in p.phases] == [
        ("baseline", 1),
        ("practice", 1),
        ("familiarisation", 2),
        ("evaluation", 2),
    ]
    assert p.n_sessions() == 2 and p.n_trials() == 7
    assert all(s.phases is None for s in p.session_specs())
    again = Protocol.model_validate(p.model_dump(mode="json"))
    assert again.phases == p.phases and again.sessions == p.sessions


def test_the_one_sitting_form_is_one_session() -> None:
    p = parse_protocol(BASE + "phases: [{name: baseline}, {name: evaluation}]\n")
    assert p.sessions is None and p.n_sessions() == 1
    assert p.session_specs() == [SessionSpec()]
    assert plan.steps(p) == ["consent", "instructions", "controls", "trial:0", "trial:1", "debrief"]
    assert {s.session for s in plan.trial_plan(p, "none")} == {1}


def test_steps_and_the_trial_plan_follow_the_sessions() -> None:
    p = parse_protocol(NESTED)
    names = plan.steps(p)
    assert names == [
        "consent", "instructions", "controls", "trial:0", "trial:1", "trial:2", "trial:3",
        "session:2", "controls", "trial:4", "trial:5", "trial:6", "debrief",
    ]  # fmt: skip
    assert [plan.session_of_step(p, i) for i in range(len(names))] == [1] * 7 + [2] * 6
    specs = plan.trial_plan(p, "psn")
    assert [s.session for s in specs] == [1, 1, 1, 1, 2, 2, 2]
    assert [s.assistance for s in specs] == ["none", "none", "psn", "psn", "none", "none", "none"]
    assert plan.session_trials(p) == [4, 3]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("opens_after_h: 24", "opens_after_h: -1"), "sessions.1.opens_after_h"),
        (("window_h: 48", "window_h: 0"), "sessions.1.window_h"),
        (("    window_h: 48\n", ""), "sessions.1.window_h: every session after the first"),
        (("    opens_after_h: 24\n", ""), "sessions.1.opens_after_h: every session after"),
        (("  - name: Day 1\n", "  - name: Day 1\n    window_h: 5\n"), "sessions.0.window_h"),
        (("      - {name: familiarisation}\n", ""), None),
        (
            ("      - {name: evaluation, trials: 2}\n", "      - {name: familiarisation}\n"),
            "phases.3: a familiarisation phase comes first",
        ),
        (
            ("      - {name: familiarisation}\n      - {name: evaluation, trials: 2}\n",
             "      - {name: evaluation, trials: 2}\n      - {name: familiarisation}\n"),
            "phases.3: a familiarisation phase comes first in its session",
        ),
        (("    window_h: 48\n", "    window_h: 48\n    completion_url: https://x.org\n"),
         "sessions.1.completion_url: needs a recruitment panel"),
    ],
)  # fmt: skip
def test_bad_sessions_name_the_field(change: tuple[str, str], field: str | None) -> None:
    text = NESTED.replace(*change)
    assert text != NESTED
    if field is None:  # still valid
        parse_protocol(text)
        return
    msg = _refused(text)
    assert msg.startswith("x.yaml: ") and field in msg, msg


def test_phases_and_sessions_together_are_refused() -> None:
    msg = _refused(NESTED + "phases: [{name: baseline}]\n")
    assert "with sessions, each session lists its phases" in msg
    msg = _refused(BASE + "phases: [{name: baseline, session: 2}]\n")
    assert "phases.0.session: the protocol has no sessions" in msg
    assert "phases: Field required" in _refused(BASE)


def test_a_session_completion_url_is_a_checked_template() -> None:
    rec = "recruitment:\n  panel: prolific\n  completion_url: https://app.prolific.com/c?cc=END\n"
    ok = (
        NESTED.replace(
            "    window_h: 48\n",
            "    window_h: 48\n    completion_url: "
            "'https://app.prolific.com/c?cc=D2&c={completion_code}'\n",
        )
        + rec
    )
    assert parse_protocol(ok).session_specs()[1].completion_url
    bad = ok.replace("{completion_code}", "{nope}")
    assert "sessions.1.completion_url: unknown placeholder {nope}" in _refused(bad)


def test_the_retention_protocol_in_the_repo() -> None:
    p, _ = load_protocol(Path("study_protocols/racing_retention.yaml"))
    assert [s.label(k) for k, s in enumerate(p.session_specs(), 1)] == ["Day 1", "Day 2", "Day 7"]
    assert plan.session_trials(p) == [4, 5, 2] and p.trial.time_limit_s <= 30
    assert p.reminders.ask_email and p.session_specs()[2].opens_after_h == 120


def test_windows_and_states() -> None:
    spec = SessionSpec(opens_after_h=24, window_h=48)
    end = dt.datetime(2026, 3, 1, 17, 30, tzinfo=dt.UTC)
    opens, closes = window(spec, end)
    assert opens == end + dt.timedelta(hours=24) and closes == opens + dt.timedelta(hours=48)
    assert state(opens, closes, opens - dt.timedelta(seconds=1)) == "waiting"
    assert state(opens, closes, opens) == "open"
    assert state(opens, closes, closes) == "closed"


def test_the_calendar_file_is_rfc_5545() -> None:
    opens = dt.datetime(2026, 3, 2, 17, 30, tzinfo=dt.UTC)
    text = calendar(
        uid="u1@psnlab",
        summary="Study: Day 2",
        description="Open until Wednesday; take part, with your link, here: " + "x" * 80,
        url="https://example.org/p/abc",
        opens_at=opens,
        closes_at=opens + dt.timedelta(hours=48),
        duration=dt.timedelta(minutes=20),
        stamp=opens,
    )
    lines = text.split("\r\n")
    assert text.endswith("\r\n") and lines[0] == "BEGIN:VCALENDAR"
    assert "DTSTART:20260302T173000Z" in lines and "DTEND:20260302T175000Z" in lines
    assert all(len(line.encode()) <= 75 for line in lines)
    unfolded = text.replace("\r\n ", "")
    assert "DESCRIPTION:Open until Wednesday\\; take part\\, with your link\\, here: x" in unfolded


def test_the_clock_file_moves_the_clock(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from server.config import get_settings

    path = tmp_path / "clock"
    monkeypatch.setenv("PSNLAB_CLOCK_FILE", str(path))
    monkeypatch.setenv("PSNLAB_CLOCK_OFFSET_S", "60")
    get_settings.cache_clear()
    try:
        assert clock.offset_s() == 60  # no file yet: the setting alone
        clock.write_offset(path, 86400)
        assert clock.offset_s() == 86400 + 60
        clock.write_offset(path, 2 * 86400)
        assert clock.offset_s() == 2 * 86400 + 60  # re-read when it changes

        class Bot:
            clock_offset_s = 3600.0

        assert clock.offset_s(Bot()) == 2 * 86400 + 60 + 3600
        real = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
        assert clock.at(real, Bot()) == real + dt.timedelta(seconds=2 * 86400 + 3660)
        path.write_text("not a number")
        assert clock.offset_s() == 2 * 86400 + 60  # a broken file keeps the last value
    finally:
        get_settings.cache_clear()


def test_forgetting_decays_the_learnt_skill_towards_the_novice() -> None:
    r = ForgettingRates()
    assert r.retained(0) == 1.0
    assert [round(r.retained(h), 2) for h in (24, 168, 720)] == [0.85, 0.71, 0.62]
    from server.sim import make_task

    for name in ("racing", "parking"):
        task = make_task(name)
        d = make_driver(name, task, np.random.default_rng(1))
        novice = d.describe()
        s = d.skill
        if name == "racing":
            s.pace[:] = 0.95
            s.line[:] = 0.9
        else:
            s.b_1, s.lock = 0.0, 0.99
        s.practice_s = 600.0
        learnt = d.describe()
        kept = d.forget(168.0)
        after = d.describe()
        assert kept == pytest.approx(r.retained(168.0))
        for key in after:
            lo, hi = sorted((novice[key], learnt[key]))
            assert lo - 1e-9 <= after[key] <= hi + 1e-9, key  # between the two
        assert after["practice_s"] == pytest.approx(600.0 * kept)
        if name == "racing":
            assert after["pace"] == pytest.approx(novice["pace"] + (0.95 - novice["pace"]) * kept)
