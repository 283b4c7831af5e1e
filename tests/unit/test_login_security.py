"""The login's parts on their own: whom X-Forwarded-For is believed from, the back-off's
arithmetic (a fake clock), and the hashing thread (one at a time, bounded, low priority)."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from server import security
from server.api.auth import LoginBackoff
from server.security import HashBusy, forwarded_client, parse_networks


def test_forwarded_for_only_from_trusted_peers() -> None:
    trusted = parse_networks("10.0.0.0/8, 192.0.2.1 ,::1")
    assert forwarded_client("203.0.113.5", ["1.2.3.4"], trusted) == "203.0.113.5"
    assert forwarded_client("203.0.113.5", [], ()) == "203.0.113.5"
    assert forwarded_client("10.0.0.2", [], trusted) == "10.0.0.2"
    # The right-most address that is not a trusted proxy; the left part is the client's own.
    assert forwarded_client("10.0.0.2", ["6.6.6.6, 198.51.100.1"], trusted) == "198.51.100.1"
    assert (
        forwarded_client("10.0.0.2", ["6.6.6.6, 198.51.100.1, 10.9.9.9"], trusted) == "198.51.100.1"
    )  # two proxies of ours in a row
    assert (
        forwarded_client("10.0.0.2", ["6.6.6.6", "198.51.100.1"], trusted) == "198.51.100.1"
    )  # several headers: one list
    assert forwarded_client("::1", ["2001:db8::7"], trusted) == "2001:db8::7"
    assert forwarded_client("::ffff:10.0.0.2", ["198.51.100.3"], trusted) == "198.51.100.3"
    # Not an address: the proxy that handed it over is the last one we can vouch for.
    assert forwarded_client("10.0.0.2", ["admin logged in"], trusted) == "10.0.0.2"
    assert forwarded_client("10.0.0.2", ["10.0.0.3, 10.0.0.4"], trusted) == "10.0.0.3"


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_backoff_doubles_per_client_and_forgets(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = Clock()
    monkeypatch.setattr("server.api.auth.time.monotonic", clock)
    b = LoginBackoff()
    for _ in range(b.PAIR_FREE):
        b.fail("eve", "203.0.113.9")
        assert b.retry_after("eve", "203.0.113.9") == 0  # typos are free
    waits = []
    for _ in range(12):
        b.fail("eve", "203.0.113.9")
        waits.append(b.retry_after("eve", "203.0.113.9"))
        assert b.retry_after("EVE", "198.51.100.7") == 0  # the owner elsewhere: never
        if len(waits) + b.PAIR_FREE <= b.CLIENT_FREE:  # other names: the client's own limit
            assert b.retry_after("ana", "203.0.113.9") == 0
        clock.t += 0.5
    assert waits == [1, 2, 4, 8, 16, 32, 64, 128, 256, 300, 300, 300]
    clock.t += b.CAP_S
    assert b.retry_after("eve", "203.0.113.9") == 0  # the cap passed: one more try
    b.fail("eve", "203.0.113.9")
    assert b.retry_after("eve", "203.0.113.9") == 300  # and the wait is the cap again
    clock.t += b.FORGET_S + 1
    b.fail("eve", "203.0.113.9")
    assert b.retry_after("eve", "203.0.113.9") == 0  # forgotten: the count starts again
    for _ in range(b.PAIR_FREE):
        b.fail("eve", "203.0.113.9")
    assert b.retry_after("eve", "203.0.113.9") == 1
    b.succeed("eve", "203.0.113.9")
    assert b.retry_after("eve", "203.0.113.9") == 0


def test_backoff_per_client_over_all_names(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = Clock()
    monkeypatch.setattr("server.api.auth.time.monotonic", clock)
    b = LoginBackoff()
    for i in range(b.CLIENT_FREE):
        b.fail(f"u{i}", "203.0.113.9")
    assert b.retry_after("ana", "203.0.113.9") == 0
    b.fail("u-last", "203.0.113.9")
    assert b.retry_after("ana", "203.0.113.9") == 1
    assert b.retry_after("ana", "203.0.113.10") == 0
    # An IPv6 client is its /64: one host may own all of it.
    for i in range(b.PAIR_FREE + 1):
        b.fail("eve", f"2001:db8:1:2::{i + 1}")
    assert b.retry_after("eve", "2001:db8:1:2:ffff::9") == 1
    assert b.retry_after("eve", "2001:db8:1:3::1") == 0


def test_hashing_runs_one_at_a_time_in_a_bounded_low_priority_thread() -> None:
    own_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    worker = security._HashWorker(queue=1)
    release, started = threading.Event(), threading.Event()

    def slow() -> int:
        started.set()
        release.wait(10)
        return threading.get_native_id()

    results: list[int] = []
    first = threading.Thread(target=lambda: results.append(worker.run(slow, bounded=True)))
    first.start()
    assert started.wait(10)
    second = threading.Thread(target=lambda: results.append(worker.run(slow, bounded=True)))
    second.start()  # waits in the queue (one place)
    while not worker.full():  # until the second holds its place
        threading.Event().wait(0.01)
    with pytest.raises(HashBusy):  # the queue is full: refused at once
        worker.run(slow, bounded=True)
    release.set()
    first.join(10)
    second.join(10)
    assert len(results) == 2 and results[0] == results[1] != threading.get_native_id()
    if sys.platform == "linux":  # that thread only is niced, not the process
        assert (
            worker.run(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
            == security.HASH_NICE
        )
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own_nice
    assert security.verify_password(security.hash_password("a password"), "a password")
    assert not security.verify_password("not a hash", "a password")
