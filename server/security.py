"""Passwords (argon2id), tokens, and who a request comes from.

Password hashing never runs on a request's thread: every argon2 hash and verification runs in
one dedicated thread at the lowest CPU priority (nice 19, Linux: that thread only, and the
threads argon2 starts inherit it), one at a time. argon2 is slow on purpose (64 MiB, 3 passes,
4 lanes: both cores for about 0.1 s on an idle development machine) and a running trial's
60 Hz tick must win every contest for the CPU. A login waits its turn behind at most
`LOGIN_QUEUE` others; beyond that it is refused at once (`HashBusy`), so a login flood costs
one hash at a time and no memory, never a queue of hashes."""

from __future__ import annotations

import hashlib
import ipaddress
import os
import secrets
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import TypeVar

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from starlette.requests import HTTPConnection

_hasher = PasswordHasher()

HASH_NICE = 19  # the hashing thread's nice value (the trial's ticks run at 0)
LOGIN_QUEUE = 4  # logins that may wait for the hashing thread; more answer 503 at once

T = TypeVar("T")


class HashBusy(Exception):
    """More logins are waiting for a password check than `LOGIN_QUEUE`: try again shortly."""


def _lower_priority() -> None:
    if sys.platform == "linux":  # setpriority on a thread id: that thread, not the process
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), HASH_NICE)
        except OSError:
            pass


class _HashWorker:
    def __init__(self, queue: int) -> None:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="argon2", initializer=_lower_priority)
        self._limit = queue + 1  # + the one being checked
        self._logins = 0
        self._lock = threading.Lock()

    def full(self) -> bool:
        """No place left for a login (a hint: `run(bounded=True)` decides)."""
        return self._logins >= self._limit

    def run(self, fn: Callable[..., T], *args: str, bounded: bool = False) -> T:
        """`fn(*args)` in the hashing thread; `bounded`: raise HashBusy rather than queue
        behind `LOGIN_QUEUE` others (logins: a flood must not pile up)."""
        if not bounded:
            return self._pool.submit(fn, *args).result()
        with self._lock:
            if self._logins >= self._limit:
                raise HashBusy()
            self._logins += 1
        try:
            return self._pool.submit(fn, *args).result()
        finally:
            with self._lock:
                self._logins -= 1


_worker = _HashWorker(LOGIN_QUEUE)


def _verify(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def hash_password(password: str) -> str:
    return _worker.run(_hasher.hash, password)


def verify_password(password_hash: str, password: str) -> bool:
    return _worker.run(_verify, password_hash, password)


def verify_login(password_hash: str, password: str) -> bool:
    """`verify_password` for a login: raises HashBusy when too many wait already."""
    return _worker.run(_verify, password_hash, password, bounded=True)


def login_queue_full() -> bool:
    """True while `verify_login` would raise HashBusy: a login can be refused before it costs
    a database query."""
    return _worker.full()


def new_password() -> str:
    return secrets.token_urlsafe(12)


def new_token() -> str:
    return secrets.token_urlsafe(32)


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


# -- the client's address --------------------------------------------------------------------

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


@lru_cache(maxsize=8)
def parse_networks(spec: str) -> tuple[Network, ...]:
    """`PSNLAB_TRUSTED_PROXIES`: a comma list of IPs and CIDRs ("10.0.0.5, 172.18.0.0/16")."""
    return tuple(
        ipaddress.ip_network(part.strip(), strict=False) for part in spec.split(",") if part.strip()
    )


def _ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        ip = ipaddress.ip_address(text.strip())
    except ValueError:
        return None
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped:
        return ip.ipv4_mapped  # ::ffff:10.0.0.5 is 10.0.0.5
    return ip


def forwarded_client(peer: str, forwarded_for: list[str], trusted: tuple[Network, ...]) -> str:
    """The client's address: the direct peer, unless the peer is a trusted proxy; then the
    right-most address of X-Forwarded-For (each proxy appends the address it saw) that is not
    itself a trusted proxy. An entry that is not an IP address stops the walk (its sender is
    the client: the proxy that handed it over is the last address we can vouch for)."""
    chain = [a for header in forwarded_for for a in header.split(",")]
    client = peer
    while (ip := _ip(client)) is not None and any(ip in net for net in trusted) and chain:
        nxt = chain.pop().strip()
        if _ip(nxt) is None:
            break
        client = nxt
    return client


def client_ip(conn: HTTPConnection) -> str:
    """The one place a request's client address is derived (login limits, audit log).

    X-Forwarded-For counts only when the direct peer is in `PSNLAB_TRUSTED_PROXIES` (default:
    none, so a forged header from anyone, loopback included, changes nothing). uvicorn's own
    proxy-header rewriting is off (`psnlab serve`), so `conn.client` is the real peer."""
    from server.config import get_settings

    peer = conn.client.host if conn.client else "unknown"
    trusted = parse_networks(get_settings().trusted_proxies)
    if not trusted:
        return peer
    return forwarded_client(peer, conn.headers.getlist("x-forwarded-for"), trusted)
