"""Alembic environment: the URL comes from the caller (server.storage.db) or the settings."""

from __future__ import annotations

from alembic import context

from server.config import get_settings
from server.storage.db import engine_for
from server.storage.models import Base, schema_comparison_filter

config = context.config
url = config.attributes.get("url") or get_settings().database_url

with engine_for(url).connect() as connection:
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:  # a table rebuilt by batch mode is dropped: with foreign keys on, SQLite would
        # cascade that drop to every row that refers to it (e.g. a trial's samples)
        connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # SQLite alters by copying tables
        compare_type=True,
        include_object=schema_comparison_filter(connection.dialect.name),
    )
    try:
        with context.begin_transaction():
            context.run_migrations()
        connection.commit()
        if sqlite:
            broken = connection.exec_driver_sql("PRAGMA foreign_key_check").all()
            if broken:
                raise RuntimeError(f"foreign keys broken by the migration: {broken[:5]}")
    finally:
        if sqlite:  # the pooled connection goes back to the app with its usual setting
            connection.exec_driver_sql("PRAGMA foreign_keys=ON")
