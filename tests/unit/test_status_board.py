"""The status board between a worker and the app (server/study/status_board.py)."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

from server.study.live_status import LiveStatus
from server.study.status_board import HEADER, SIZE, StatusBoard

ROOT = Path(__file__).resolve().parents[2]


def test_the_reader_sees_nothing_then_the_newest_status() -> None:
    app = StatusBoard.create()
    try:
        worker = StatusBoard(app.path)
        assert app.read() is None
        for tick in range(5):
            assert worker.write((7, LiveStatus(tick=tick, phase="driving", x=tick * 1.5)))
        trial_id, status = app.read()
        assert trial_id == 7 and status.tick == 4 and status.x == 6.0
        assert app.read()[1] is status  # unpickled once per write
        worker.write((7, LiveStatus(tick=5)))
        assert app.read()[1].tick == 5
    finally:
        app.close()


def test_a_write_under_way_or_a_torn_one_is_never_returned() -> None:
    app = StatusBoard.create()
    try:
        worker = StatusBoard(app.path)
        worker.write("whole")
        assert app.read() == "whole"
        version = HEADER.unpack_from(app._map, 0)[0]
        struct.pack_into("<Q", app._map, 0, version + 1)  # odd: as while the worker writes
        assert app.read() is None
        struct.pack_into("<Q", app._map, 0, version)
        app._map[HEADER.size] ^= 0xFF  # a byte the checksum does not match
        assert StatusBoard(app.path).read() is None  # a reader that has not seen it whole
    finally:
        app.close()


def test_a_value_too_large_is_refused_and_the_last_one_stays() -> None:
    app = StatusBoard.create()
    try:
        assert app.write({"beam": [0.0] * 4})
        assert not app.write(b"x" * SIZE)
        assert app.read() == {"beam": [0.0] * 4}
    finally:
        app.close()


def test_another_process_writes_and_the_file_can_go_at_once() -> None:
    app = StatusBoard.create()
    try:
        script = (
            "import sys; from server.study.status_board import StatusBoard; "
            "b = StatusBoard(sys.argv[1]); print('open', flush=True); "
            "sys.stdin.readline(); b.write((3, 'from the worker'))"
        )
        child = subprocess.Popen(
            [sys.executable, "-c", script, app.path],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert child.stdout is not None and child.stdin is not None
        assert child.stdout.readline().strip() == "open"
        app.unlink()  # both have it mapped: the file is not needed any more
        assert not Path(app.path).exists()
        child.stdin.write("\n")
        child.stdin.close()
        assert child.wait(30) == 0
        assert app.read() == (3, "from the worker")
    finally:
        app.close()
