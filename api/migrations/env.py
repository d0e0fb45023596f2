"""Alembic's entry point for the service's schema. The service runs it from api.db.migrate() with the
connection in config.attributes; `alembic -c api/migrations/alembic.ini` is not needed."""

from alembic import context

from api.db import Base

connection = context.config.attributes["connection"]
# Batch mode: SQLite alters a table by copying it, which later migrations that change columns need.
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                  compare_type=True)
with context.begin_transaction():
    context.run_migrations()
