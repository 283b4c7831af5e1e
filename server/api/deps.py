"""The request's database session as a dependency: `session: SessionDep`.

One session per request, from `db.session_scope()` (the configured database): committed when
the handler returns, rolled back when it raises (an HTTPException after a write too), and
closed. `scope="function"`: FastAPI finishes the dependency when the handler (and the answer's
serialisation) is done and *before* the answer is sent, so a client that gets its 2xx can read
what was written, and nothing answered is lost in a crash after the reply (the default scope,
"request", would commit only after the answer has gone out). Under `StoreRoute`
(server/api/participant.py) the commit also happens inside its guard: a store that cannot
write at commit answers 503 like any other store failure.

A handler that deliberately uses several short sessions (streams, the idempotency layer, a
trial's start, logins that hold no connection while a hash is checked) opens them itself with
`db.session_scope()` and says why."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends
from sqlalchemy.orm import Session

from server.storage import db


def request_session() -> Iterator[Session]:
    """The request's session: commit on success, rollback on error (db.session_scope)."""
    with db.session_scope() as session:
        yield session


SessionDep = Annotated[Session, Depends(request_session, scope="function")]
