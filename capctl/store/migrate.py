"""Schema migrations by Alembic (docs/results-db.md, Migrations).

The environment and the revisions are package data (``capctl/store/migrations/``); the Alembic
configuration is built here, in code (no ``alembic.ini`` to find). One revision per schema version:
each revision module says which (``schema_version``) and records it in ``schema_info``, so
``schema_info.version`` (``SCHEMA_VERSION`` at head) stays the version a person reads and the
bundles record. Every function here runs on a connection the caller holds inside the transaction
that holds the database's write lock (:class:`capctl.store.db.Store`); Alembic commits nothing.

A database capctl made before its migrations were Alembic's has ``schema_info`` but no
``alembic_version``: it is recognised by its ``schema_info.version`` (:func:`revision_of`) and
stamped at that revision the first time it is upgraded. One at today's version needs no upgrade,
and is not written to on opening (a results bundle read in place stays byte for byte as shipped).
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Connection

__all__ = ["MIGRATIONS_DIR", "config", "scripts", "head", "revision_of", "current", "stamp", "upgrade"]

MIGRATIONS_DIR = Path(__file__).resolve().with_name("migrations")


def config(connection: Connection | None = None, url: str | None = None) -> Config:
    """Alembic's configuration of capctl's migrations, on ``connection`` (or, for Alembic's own commands
    such as ``alembic.command.revision``, on a database ``url``)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["connection"] = connection
    return cfg


def scripts() -> ScriptDirectory:
    return ScriptDirectory.from_config(config())


def head() -> str:
    """The newest revision: today's schema."""
    return scripts().get_current_head()


def revision_of(schema_version: int) -> str | None:
    """The revision that brings a database to ``schema_version`` (None: no revision does)."""
    for script in scripts().walk_revisions():
        if getattr(script.module, "schema_version", None) == schema_version:
            return script.revision
    return None


def current(connection: Connection) -> str | None:
    """The revision the database is stamped at (None: none, a database of before Alembic)."""
    return MigrationContext.configure(connection).get_current_revision()


def stamp(connection: Connection, revision: str = "head") -> None:
    """Record ``revision`` as the database's, changing nothing else (a database made at head)."""
    command.stamp(config(connection), revision)


def upgrade(connection: Connection, schema_version: int) -> None:
    """Bring the database to head; one of before Alembic (no revision recorded) is first stamped at
    the revision of its ``schema_version``."""
    if current(connection) is None:
        start = revision_of(schema_version)
        if start is None:
            raise ValueError(f"no migration starts from schema version {schema_version}")
        stamp(connection, start)
    command.upgrade(config(connection), "head")
