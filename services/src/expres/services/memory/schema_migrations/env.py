"""Alembic environment: migrations run on the connection that services/src/expres/services/memory/migrations.py passes in
(`config.attributes["connection"]`), so the URL, the pool and the SQLite pragmas are the service's."""

from __future__ import annotations

from alembic import context

connection = context.config.attributes["connection"]
# render_as_batch: SQLite cannot ALTER most things; batch mode copies the table (later migrations).
context.configure(connection=connection, render_as_batch=connection.dialect.name == "sqlite")
with context.begin_transaction():
    context.run_migrations()
