"""Alembic environment: the URL comes from the caller (server.storage.db) or the settings."""

from __future__ import annotations

from alembic import context

from server.config import get_settings
from server.storage.db import engine_for
from server.storage.models import Base, schema_comparison_filter

config = context.config
url = config.attributes.get("url") or get_settings().database_url

with engine_for(url).connect() as connection:
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # SQLite alters by copying tables
        compare_type=True,
        include_object=schema_comparison_filter(connection.dialect.name),
    )
    with context.begin_transaction():
        context.run_migrations()
    connection.commit()
