"""A participant's live status from their worker to the app: one shared mapping that always
holds the newest status, read by the app when it needs one.

Through the worker's pipe, the status took a thread of the worker, waking 20 times a second to
pickle and send it, and a wake-up of the app's receiving thread for each one
(docs/performance.md). Here the trial's own thread writes each status into a mapping that both
processes share (a file under /dev/shm, unlinked by the app once both ends hold it), and the
app reads it when a socket or a dashboard asks: no thread, no wake-up, never a stale queue.

A write makes the version odd, stores the pickled value with its CRC-32, and makes the version
even. A reader retries while the version is odd or changed under it, or while the CRC does
not match, which also catches a torn read on a memory model weaker than x86's: it never
returns half a status.
"""

from __future__ import annotations

import mmap
import os
import pickle
import struct
import tempfile
import zlib
from typing import Any

HEADER = struct.Struct("<QII")  # version, length, crc32
SIZE = 1 << 16  # a status with its beam record is ~1-2 KB pickled
RETRIES = 100
_DIR = "/dev/shm" if os.path.isdir("/dev/shm") else None  # memory, where the OS has it


class StatusBoard:
    """`StatusBoard.create()` in the app (its `path` goes to the worker), `StatusBoard(path)` in
    the worker; `write(value)` there, `read()` here."""

    def __init__(self, path: str) -> None:
        self.path = path
        fd = os.open(path, os.O_RDWR)
        try:
            self._map = mmap.mmap(fd, SIZE)
        finally:
            os.close(fd)
        self._written = HEADER.unpack_from(self._map, 0)[0]  # the writer's version
        self._seen: tuple[int, Any] = (0, None)  # the reader's last (version, value)

    @classmethod
    def create(cls) -> StatusBoard:
        fd, path = tempfile.mkstemp(prefix="psnlab-status-", dir=_DIR)
        try:
            os.ftruncate(fd, SIZE)
        finally:
            os.close(fd)
        return cls(path)

    def write(self, value: Any) -> bool:
        """Publish `value` (one writer); False when it is too large to hold (not published)."""
        data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        if len(data) > SIZE - HEADER.size:
            return False
        m, v = self._map, self._written
        struct.pack_into("<Q", m, 0, v + 1)  # odd: a write is under way
        m[HEADER.size : HEADER.size + len(data)] = data
        struct.pack_into("<II", m, 8, len(data), zlib.crc32(data))
        self._written = v + 2
        struct.pack_into("<Q", m, 0, v + 2)
        return True

    def read(self) -> Any | None:
        """The newest value written, or None (none yet, or no whole one after RETRIES tries).
        Unpickled once per write: the app reads a status several times (socket, dashboards)."""
        m = self._map
        for _ in range(RETRIES):
            version, length, crc = HEADER.unpack_from(m, 0)
            if version == 0:
                return None
            if version == self._seen[0]:
                return self._seen[1]
            if version % 2 or length > SIZE - HEADER.size:
                continue  # a write is under way
            data = m[HEADER.size : HEADER.size + length]
            if HEADER.unpack_from(m, 0)[0] == version and zlib.crc32(data) == crc:
                self._seen = (version, pickle.loads(data))
                return self._seen[1]
        return None

    def unlink(self) -> None:
        """Remove the file; the mappings of both ends stay valid."""
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass

    def close(self) -> None:
        self.unlink()
        self._map.close()
