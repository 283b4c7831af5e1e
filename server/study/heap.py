"""Freed memory handed back to the system (glibc's `malloc_trim`): freed heap pages otherwise
stay resident, in the fork server and in every worker forked from it."""

from __future__ import annotations

import ctypes


def trim() -> None:
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to hand back
        pass
