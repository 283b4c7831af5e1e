"""A small SMTP server on 127.0.0.1 for the tests (asyncio, in a thread of its own): enough of
RFC 5321 for smtplib — EHLO/HELO, AUTH PLAIN, MAIL, RCPT, DATA (with dot-unstuffing), RSET,
NOOP, QUIT — keeping every message it accepts. No TLS: the tests' sender uses
PSNLAB_SMTP_SECURITY=none against it."""

from __future__ import annotations

import asyncio
import base64
import threading
from dataclasses import dataclass, field
from email import message_from_bytes, policy
from email.message import EmailMessage
from typing import Any


@dataclass
class Received:
    mail_from: str
    rcpt_to: list[str]
    data: bytes
    user: str | None

    @property
    def message(self) -> EmailMessage:
        msg = message_from_bytes(self.data, policy=policy.default)
        assert isinstance(msg, EmailMessage)
        return msg


@dataclass
class SmtpServer:
    user: str = "lab"
    password: str = "secret"
    messages: list[Received] = field(default_factory=list)
    port: int = 0
    refuse_data: bool = False  # answer DATA with 451 (a server that cannot take mail now)

    def __post_init__(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="test-smtp")
        self._server: Any = None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def start() -> None:
            self._server = await asyncio.start_server(self._session, "127.0.0.1", 0)
            self.port = self._server.sockets[0].getsockname()[1]
            self._ready.set()

        self._loop.run_until_complete(start())
        self._loop.run_forever()

    def start(self) -> SmtpServer:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("the test SMTP server did not start")
        return self

    def stop(self) -> None:
        async def close() -> None:
            self._server.close()
            await self._server.wait_closed()

        asyncio.run_coroutine_threadsafe(close(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        async def say(line: str) -> None:
            writer.write((line + "\r\n").encode())
            await writer.drain()

        await say("220 test-smtp ready")
        mail_from, rcpt, user = "", [], None
        try:
            while raw := await reader.readline():
                line = raw.decode("utf-8", "replace").rstrip("\r\n")
                verb = line.split(" ", 1)[0].upper()
                arg = line[len(verb) :].strip()
                if verb == "EHLO":
                    await say("250-test-smtp")
                    await say("250-AUTH PLAIN")
                    await say("250 8BITMIME")
                elif verb == "HELO":
                    await say("250 test-smtp")
                elif verb == "AUTH":
                    mech, _, token = arg.partition(" ")
                    if mech.upper() != "PLAIN" or not token:
                        await say("504 only AUTH PLAIN with its token")
                        continue
                    parts = base64.b64decode(token).split(b"\0")
                    if parts[1:] == [self.user.encode(), self.password.encode()]:
                        user = self.user
                        await say("235 authenticated")
                    else:
                        await say("535 bad credentials")
                elif verb == "MAIL":
                    mail_from, rcpt = arg.partition(":")[2].strip().strip("<>"), []
                    await say("250 ok")
                elif verb == "RCPT":
                    rcpt.append(arg.partition(":")[2].strip().strip("<>"))
                    await say("250 ok")
                elif verb == "DATA":
                    if self.refuse_data:
                        await say("451 try again later")
                        continue
                    await say("354 end with <CRLF>.<CRLF>")
                    body = bytearray()
                    while (chunk := await reader.readline()) not in (b".\r\n", b".\n", b""):
                        body += chunk[1:] if chunk.startswith(b"..") else chunk
                    self.messages.append(Received(mail_from, list(rcpt), bytes(body), user))
                    await say("250 queued")
                elif verb in ("RSET", "NOOP"):
                    await say("250 ok")
                elif verb == "QUIT":
                    await say("221 bye")
                    break
                else:
                    await say("502 not implemented")
        finally:
            writer.close()
