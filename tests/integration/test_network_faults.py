"""Network faults: a dropped and restored connection resumes the trial; one that stays away past
the protocol's grace interrupts it (and it is run again); gaps in the controls trip the
watchdog, which brakes; the event log says what happened."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import sqlalchemy as sa
import websockets

from server.testing.harness import LiveServer
from tests.support.scripted import Scripted

PROTOCOL = "tests/data/short_grace.yaml"  # 6 s trials, reconnect grace 4 s


def test_drop_restore_gaps_and_timeout(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'n.sqlite'}"
    server = LiveServer(url, tmp_path / "server.log")
    code = server.create_study(PROTOCOL, 1)[0]
    server.start()
    try:
        p = Scripted(server.base, code)
        p.to_first_trial()

        async def bursty() -> None:
            """Trial 1: drive, pause sending for 0.6 s twice, drop the socket for 1 s."""
            ws_url = server.base.replace("http", "ws") + f"/ws/p/{code}"
            # close_timeout: a dropped network sends no closing handshake to wait for
            async with websockets.connect(ws_url, close_timeout=0.1) as ws:
                await asyncio.to_thread(p.start_trial)
                for gap in (1.6, 0.6, 0.6):
                    for seq in range(40):
                        await ws.send(
                            json.dumps(
                                {
                                    "type": "control",
                                    "seq": seq,
                                    "t": 0,
                                    "steer": 0,
                                    "throttle": 1,
                                    "brake": 0,
                                }
                            )
                        )
                        await asyncio.sleep(1 / 60)
                    await asyncio.sleep(gap)  # the first "gap" covers the countdown
            await asyncio.sleep(0.5)  # dropped, well within the grace
            await p.drive(30, until_end=True, start=False)  # restored: the trial resumes

        asyncio.run(bursty())
        assert p.state()["step"] == "trial:1"
        # Trial 2: the participant goes away for longer than the grace.
        asyncio.run(p.drive(2.0))
        asyncio.run(asyncio.sleep(8.0))
        state = p.state()
        assert state["step"] == "trial:1" and state["trial"]["interrupted_before"]
        eng = sa.create_engine(url)
        with eng.connect() as c:
            rows = c.execute(
                sa.text("select id, seq, status, end_reason from trials order by id")
            ).all()
            assert [(r.seq, r.status, r.end_reason) for r in rows] == [
                (0, "completed", "time_limit"),
                (1, "interrupted", "disconnected"),
            ]
            braked = c.execute(
                sa.text(
                    "select count(*) from samples where trial_id=:i and brake_raw = 1 "
                    "and throttle_raw = 0"
                ),
                {"i": rows[0].id},
            ).scalar()
            ticks = c.execute(
                sa.text("select count(*), max(tick) from samples where trial_id=:i"),
                {"i": rows[0].id},
            ).one()
            actions = c.execute(sa.text("select action from events order by id")).scalars().all()
        assert braked >= 2 * (36 - 15)  # each 0.6 s gap: ~36 ticks, 15 before the watchdog
        assert ticks == (360, 360)  # the drop paused the trial: no tick lost or added
        assert actions.count("trial.interrupted") == 1 and "trial.completed" in actions
    finally:
        server.stop()
