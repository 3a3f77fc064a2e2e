"""Opening the results database: engine, schema check, and the one place sessions live."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import create_engine, event, inspect, select, update
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from capctl.errors import CapctlError, UserError
from capctl.store.models import SCHEMA_VERSION, Base, SchemaInfo

__all__ = ["Store", "default_db_url", "utcnow"]


def utcnow() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


def default_db_url(results_dir: str | os.PathLike[str] = "results") -> str:
    """``$CAPCTL_DB``, else SQLite at ``<results>/capctl.db``."""
    env = os.environ.get("CAPCTL_DB")
    if env:
        return env
    return f"sqlite:///{Path(results_dir) / 'capctl.db'}"


class Store:
    """A results database: ``Store(url)``; ``with store.session() as s: ...`` commits or rolls back."""

    def __init__(self, url: str, results_dir: str | os.PathLike[str] = "results", create: bool = True) -> None:
        self.results_dir = Path(results_dir)
        try:
            u = make_url(url)
        except ArgumentError:
            raise UserError(f"not a database URL: {url!r} (e.g. sqlite:///results/capctl.db, "
                            "postgresql+psycopg://user@host/db)") from None
        kwargs: dict = {}
        if u.get_backend_name() == "sqlite" and u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
            kwargs["connect_args"] = {"timeout": 30}
        try:
            self.engine: Engine = create_engine(u, **kwargs)
        except Exception as exc:  # missing driver, bad options
            raise UserError(f"cannot open database {u.render_as_string(hide_password=True)}: {exc}") from None
        if u.get_backend_name() == "sqlite":
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self.url = u.render_as_string(hide_password=True)
        self._check_schema(create)

    def _check_schema(self, create: bool) -> None:
        try:
            names = set(inspect(self.engine).get_table_names())
        except OperationalError as exc:
            raise CapctlError(f"cannot open database {self.url}: {exc.orig}") from None
        if "schema_info" not in names:
            if names - {"schema_info"}:
                raise UserError(f"{self.url} holds tables but no capctl schema version: not a capctl database")
            if not create:
                raise UserError(f"{self.url} is not a capctl database (no schema)")
            Base.metadata.create_all(self.engine)
            from capctl import __version__

            with self.session() as s:
                s.add(SchemaInfo(id=1, version=SCHEMA_VERSION, created_at=utcnow(), capctl_version=__version__))
            return
        with self.session() as s:
            info = s.scalar(select(SchemaInfo).where(SchemaInfo.id == 1))
        if info is not None and info.version in MIGRATIONS and info.version < SCHEMA_VERSION:
            self._migrate(info.version)
            with self.session() as s:
                info = s.scalar(select(SchemaInfo).where(SchemaInfo.id == 1))
        if info is None or info.version != SCHEMA_VERSION:
            found = None if info is None else info.version
            raise UserError(f"{self.url} has schema version {found}; this capctl needs {SCHEMA_VERSION} "
                            "(see docs/results-db.md for migrating)")

    def _migrate(self, version: int) -> None:
        """Bring an older schema up to date, one recorded step at a time, in one transaction each."""
        while version < SCHEMA_VERSION:
            MIGRATIONS[version](self.engine)
            version += 1
            with self.session() as s:
                s.execute(update(SchemaInfo).where(SchemaInfo.id == 1).values(version=version))

    @contextmanager
    def session(self) -> Iterator[Session]:
        s = self._sessions()
        try:
            yield s
            s.commit()
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    def dispose(self) -> None:
        self.engine.dispose()


def _v1_to_v2(engine: Engine) -> None:
    """Schema 2 adds the queue's tables (jobs, job_deps); nothing else changes."""
    from capctl.store.models import Job, JobDep

    Base.metadata.create_all(engine, tables=[Job.__table__, JobDep.__table__])


#: version -> the step that upgrades a database of that version to the next one
MIGRATIONS = {1: _v1_to_v2}


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()
