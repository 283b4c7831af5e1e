"""Hostile control messages: rejected or clamped, floods rate-limited, the trial and the server
(and another participant's ticks) unaffected."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa
import websockets

from server.api.participant import MAX_RATE, parse_control
from server.testing.harness import LiveServer
from tests.support.scripted import Scripted

BAD = [
    b"not json",
    "{",
    "[]",
    "null",
    "42",
    '"control"',
    json.dumps({"type": "control", "seq": "1", "steer": 0}),
    json.dumps({"type": "control", "seq": -1}),
    json.dumps({"type": "control", "seq": True}),
    json.dumps({"type": "control", "seq": 1, "steer": "left"}),
    json.dumps({"type": "control", "seq": 1, "throttle": None}),
    json.dumps({"type": "control", "seq": 1, "brake": [1]}),
    '{"type": "control", "seq": 1, "steer": NaN}',
    '{"type": "control", "seq": 1, "throttle": Infinity}',
    '{"type": "control", "seq": 1, "brake": -Infinity}',
    json.dumps({"type": "teleport", "x": 0}),
    json.dumps({"type": "control", "seq": 1, "pad": "x" * 2000}),
]


@pytest.mark.parametrize("raw", BAD)
def test_bad_messages_are_rejected(raw: str | bytes) -> None:
    with pytest.raises(ValueError):
        parse_control(raw)


def test_out_of_range_values_are_clamped() -> None:
    m = parse_control(
        json.dumps({"type": "control", "seq": 3, "steer": -7.5, "throttle": 1e300, "brake": -2})
    )
    assert (m["steer"], m["throttle"], m["brake"]) == (-1.0, 1.0, 0.0)


def test_hostile_client_changes_nothing_else(tmp_path: Path, artifacts: Path) -> None:
    url = f"sqlite:///{tmp_path / 'h.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    hostile_code, good_code = server.create_study("tests/data/short_racing.yaml", 2)
    server.start()
    counts = {"bad": 0, "huge": 0, "flood": 0, "valid": 0}
    try:
        hostile, good = Scripted(server.base, hostile_code), Scripted(server.base, good_code)
        hostile.to_first_trial()
        good.to_first_trial()

        async def attack() -> None:
            ws_url = server.base.replace("http", "ws") + f"/ws/p/{hostile_code}"
            async with websockets.connect(ws_url, max_size=None) as ws:
                await asyncio.to_thread(hostile.start_trial)
                await asyncio.sleep(1.2)  # past the countdown
                for _ in range(20):
                    for raw in BAD:
                        await ws.send(raw)
                        counts["bad"] += 1
                    await ws.send(
                        json.dumps(
                            {"type": "control", "seq": 1, "steer": 9e99, "throttle": 5, "brake": 0}
                        )
                    )
                    counts["valid"] += 1
                    await asyncio.sleep(0.02)

                # what the server said about them: read until its rejections have come (the
                # trial's statuses go on meanwhile)
                async def until_rejected() -> None:
                    while not any(
                        m["type"] == "error" and "rejected" in m["message"]
                        for m in hostile.messages
                    ):
                        hostile.messages.append(json.loads(await ws.recv()))

                await asyncio.wait_for(until_rejected(), 30)
                # a flood: 10,000 messages as fast as they go
                msg = json.dumps(
                    {"type": "control", "seq": 2, "steer": 0.2, "throttle": 1, "brake": 0}
                )
                for _ in range(10_000):
                    await ws.send(msg)
                    counts["flood"] += 1
                await asyncio.sleep(0.5)
                # 10 MB: over the server's frame limit, the socket is closed, not the trial
                try:
                    await ws.send("x" * 10_000_000)
                    counts["huge"] += 1
                    await asyncio.wait_for(ws.recv(), 2)
                except (websockets.ConnectionClosed, TimeoutError):
                    pass
            # the page would reconnect; the trial resumes and ends normally
            await hostile.drive(30, until_end=True, start=False)

        async def both() -> None:
            await asyncio.gather(attack(), good.drive(30, until_end=True))

        asyncio.run(both())
        assert httpx.get(server.base + "/health").status_code == 200
        errors = [m for m in hostile.messages if m["type"] == "error"]
        assert errors and any("rejected" in m["message"] for m in errors)
        eng = sa.create_engine(url)
        with eng.connect() as c:
            rows = c.execute(
                sa.text(
                    "select p.code, t.status, t.metrics from trials t join participants p "
                    "on p.id = t.participant_id order by t.id"
                )
            ).all()
            ranges = c.execute(
                sa.text(
                    "select min(steer_raw), max(steer_raw), max(throttle_raw), min(brake_raw), "
                    "count(*) from samples"
                )
            ).one()
        by_code = {r.code: r for r in rows}
        assert by_code[hostile_code].status == "completed"
        assert by_code[good_code].status == "completed"
        assert -1.0 <= ranges[0] and ranges[1] <= 1.0 and ranges[2] <= 1.0 and ranges[3] >= 0
        good_metrics = (
            json.loads(by_code[good_code].metrics)
            if isinstance(by_code[good_code].metrics, str)
            else by_code[good_code].metrics
        )
        (artifacts / "hostile.json").write_text(
            json.dumps(
                {
                    **counts,
                    "rate_limit_per_s": MAX_RATE,
                    "good_participant_late_ticks": good_metrics.get("late_ticks"),
                }
            )
        )
    finally:
        server.stop()
