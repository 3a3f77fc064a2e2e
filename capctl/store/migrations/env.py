"""Alembic's environment for the results database: migrations run on the connection that
:mod:`capctl.store.migrate` hands over (``config.attributes["connection"]``), inside the transaction
that holds the database's write lock; alembic begins and commits nothing of its own there."""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from capctl.store.models import Base

config = context.config
target_metadata = Base.metadata


def _run(connection) -> None:
    # render_as_batch: SQLite alters a table by copying it (ALTER TABLE is limited there)
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata,
                      literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()
elif config.attributes.get("connection") is not None:
    _run(config.attributes["connection"])
else:  # a URL (``capctl.store.migrate.config(url)``, e.g. to write a new revision with alembic's commands)
    engine = create_engine(config.get_main_option("sqlalchemy.url"))
    try:
        with engine.begin() as conn:
            _run(conn)
    finally:
        engine.dispose()
