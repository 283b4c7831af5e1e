"""The participant's controls from the app to their worker: a pair of datagram sockets, one
control (seq, steer, throttle, brake) a datagram, the newest wins.

The worker's tick thread reads it at the start of each tick (`ControlReceiver.drain`), so a
control wakes no thread of its own: through the worker's command pipe each of the 60 a second
woke its main thread and took the GIL from the tick (0.008 of a core per participant,
docs/performance.md). The app's end never blocks: when a worker is not reading (a trial
paused or starting, none running) and the socket's buffer is full, a control is dropped, and
the next one, newer, is what the tick would have used anyway.
"""

from __future__ import annotations

import socket
import struct

FORMAT = struct.Struct("<qddd")  # seq, steer, throttle, brake


def control_pair() -> tuple[ControlSender, socket.socket]:
    """The app's sender, and the socket to hand to the worker (for its `ControlReceiver`)."""
    app, worker = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    return ControlSender(app), worker


class ControlSender:
    """The app's end; `send` never blocks and never raises."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self._sock = sock

    def send(self, seq: int, steer: float, throttle: float, brake: float) -> bool:
        """True when the control was queued; False when dropped (buffer full, worker gone)."""
        try:
            self._sock.send(FORMAT.pack(seq, steer, throttle, brake))
            return True
        except OSError:  # BlockingIOError (full), ECONNREFUSED / EPIPE (the worker is gone)
            return False

    def close(self) -> None:
        self._sock.close()


class ControlReceiver:
    """The worker's end, read by the tick thread."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self._sock = sock

    def drain(self) -> tuple[int, float, float, float] | None:
        """The newest control waiting, or None; the older ones are consumed with it."""
        newest = None
        while True:
            try:
                data = self._sock.recv(FORMAT.size)
            except OSError:  # BlockingIOError: nothing more waits
                break
            if len(data) == FORMAT.size:
                newest = data
            elif not data:
                break
        return None if newest is None else FORMAT.unpack(newest)

    def close(self) -> None:
        self._sock.close()
