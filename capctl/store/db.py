"""Opening the results database: engine, schema check (created at head, older ones upgraded by
:mod:`capctl.store.migrate`), and the one place sessions live."""

from __future__ import annotations

import os
import random
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar
from urllib.parse import quote

from sqlalchemy import create_engine, event, inspect, select, text
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from capctl.errors import CapctlError, UserError
from capctl.store.models import SCHEMA_VERSION, Base, SchemaInfo

T = TypeVar("T")

__all__ = ["Store", "default_db_url", "sqlite_path", "utcnow", "is_memory_url", "password_hidden",
           "retry_on_conflict"]

_SQLITE_MAGIC = b"SQLite format 3\x00"
#: any fixed number: the PostgreSQL advisory lock that serializes creating the schema
_PG_CREATE_LOCK = 0x6361_7063


def utcnow() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


def retry_on_conflict(once: Callable[[], T]) -> T:
    """``once()`` (a find-or-make in its own session), called again when its insert lost a race on a
    unique key to another process (:class:`~sqlalchemy.exc.IntegrityError`, its session rolled
    back): the second call finds the row the other one made. A conflict twice in a row is real."""
    try:
        return once()
    except IntegrityError:
        return once()


def default_db_url(results_dir: str | os.PathLike[str] = "results") -> str:
    """``$CAPCTL_DB``, else SQLite at ``<results>/capctl.db``."""
    env = os.environ.get("CAPCTL_DB")
    if env:
        return env
    return f"sqlite:///{Path(results_dir) / 'capctl.db'}"


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite file URL (None for another database, an in-memory one or no URL at all)."""
    try:
        u = make_url(url)
    except ArgumentError:
        return None
    if u.get_backend_name() != "sqlite" or is_memory_url(url):
        return None
    return Path(u.database)


def password_hidden(url: str) -> str | None:
    """``url`` with its password masked (``***``), or None when it has none (or is no database URL)."""
    try:
        u = make_url(url)
    except Exception:  # not a URL SQLAlchemy reads
        return None
    return u.render_as_string(hide_password=True) if u.password else None


def is_memory_url(url: str) -> bool:
    """Whether ``url`` is an in-memory SQLite database (one per connection: no other process sees it)."""
    try:
        u = make_url(url)
    except ArgumentError:
        return False
    return u.get_backend_name() == "sqlite" and (not u.database or u.database == ":memory:"
                                                 or "mode=memory" in u.database)


class Store:
    """A results database: ``Store(url)``; ``with store.session() as s: ...`` commits or rolls back.

    A SQLite file that this process cannot write (a read-only mount, a shipped copy) is opened
    read-only: every command that only reads works on it, and a write is refused with one line.
    """

    def __init__(self, url: str, results_dir: str | os.PathLike[str] = "results", create: bool = True) -> None:
        self.results_dir = Path(results_dir)
        self.read_only = False
        self.created = False  # whether this Store made the database's schema (a new database)
        #: ``sink(run_id, rows)`` for every batch of metrics recorded through this Store (``--tensorboard``)
        self.metric_sinks: list = []
        if self.results_dir.exists() and not self.results_dir.is_dir():
            raise UserError(f"the results directory {self.results_dir} is a file, not a directory")
        try:
            u = make_url(url)
        except ArgumentError:
            raise UserError(f"not a database URL: {url!r} (e.g. sqlite:///results/capctl.db, "
                            "postgresql+psycopg://user@host/db)") from None
        self.url = u.render_as_string(hide_password=True)
        kwargs: dict = {}
        sqlite_file = u.get_backend_name() == "sqlite" and not is_memory_url(url)
        if sqlite_file:
            path = Path(u.database)
            self._check_sqlite_file(path)
            if path.exists() and not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)):
                self.read_only = True
                kwargs["creator"] = lambda: _connect_read_only(path)
            else:
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    raise UserError(f"cannot create the database {path}: {exc.strerror} "
                                    f"({exc.filename or path.parent})") from None
                if not os.access(path.parent, os.W_OK):
                    raise UserError(f"cannot create the database {path}: {path.parent} is not writable")
                kwargs["connect_args"] = {"timeout": 30}
        try:
            self.engine: Engine = create_engine(u, **kwargs)
        except Exception as exc:  # missing driver, bad options
            raise UserError(f"cannot open database {self.url}: {exc}") from None
        if u.get_backend_name() == "sqlite":
            event.listen(self.engine, "connect", _sqlite_pragmas_ro if self.read_only else _sqlite_pragmas)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        try:
            self._check_schema(create)
        except BaseException:
            self.engine.dispose()
            raise

    def _check_sqlite_file(self, path: Path) -> None:
        """One line for a path that is not a SQLite database: a directory, another file, a truncated one."""
        if path.is_dir():
            raise UserError(f"the database {path} is a directory, not a SQLite file")
        if not path.exists() or path.stat().st_size == 0:
            return
        try:
            with open(path, "rb") as f:
                head = f.read(100)
        except OSError as exc:
            raise UserError(f"cannot read the database {path}: {exc.strerror}") from None
        if not head.startswith(_SQLITE_MAGIC):
            raise UserError(f"{path} is not a SQLite database (a capctl results database is made by capctl)")
        if len(head) == 100:
            page = int.from_bytes(head[16:18], "big")
            page = 65536 if page == 1 else page
            pages = int.from_bytes(head[28:32], "big")
            counter_valid = head[24:28] == head[92:96]
            # only while no connection has it open (no -wal file): a checkpoint writes the header first
            idle = not Path(f"{path}-wal").exists()
            if idle and counter_valid and pages and path.stat().st_size < page * pages:
                raise UserError(f"the database {path} is truncated ({path.stat().st_size:,} bytes of "
                                f"{page * pages:,}): restore it from a copy")
        else:
            raise UserError(f"the database {path} is truncated ({len(head)} bytes): restore it from a copy")

    def _check_schema(self, create: bool) -> None:
        try:
            names = set(inspect(self.engine).get_table_names())
        except DBAPIError as exc:
            raise UserError(f"cannot open database {self.url}: {_reason(exc)}") from None
        if "schema_info" not in names:
            if names - {"schema_info"}:
                raise UserError(f"{self.url} holds tables but no capctl schema version: not a capctl database")
            if not create:
                raise UserError(f"{self.url} is not a capctl database (no schema)")
            if self.read_only:
                raise UserError(f"{self.url} is read-only and holds no capctl schema: not a capctl database")
            self._create()
            return
        with self.session() as s:
            info = s.scalar(select(SchemaInfo).where(SchemaInfo.id == 1))
        if info is not None and info.version < SCHEMA_VERSION and _upgradable(info.version):
            if self.read_only:
                raise UserError(f"{self.url} has schema version {info.version} and is read-only: this capctl needs "
                                f"{SCHEMA_VERSION}; open it once where it is writable to migrate it "
                                "(docs/results-db.md, Migrations)")
            self._upgrade()
            with self.session() as s:
                info = s.scalar(select(SchemaInfo).where(SchemaInfo.id == 1))
        if info is None or info.version != SCHEMA_VERSION:
            found = None if info is None else info.version
            raise UserError(f"{self.url} has schema version {found}; this capctl needs {SCHEMA_VERSION} "
                            "(docs/results-db.md, Migrations)")

    def _locked(self, conn) -> None:
        """Take the database's write lock for the transaction ``conn`` begins: a second process
        creating or upgrading the schema at the same moment waits, then finds it done."""
        if self.engine.dialect.name == "sqlite":
            conn.exec_driver_sql("BEGIN IMMEDIATE")  # waits (busy timeout) for a concurrent writer
        elif self.engine.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_CREATE_LOCK})

    def _create(self) -> None:
        """Create the schema at head (the models' tables, ``schema_info``, Alembic's revision) in one
        transaction that holds the database's write lock, so that two processes opening a new
        database at once create it once (the second finds it made)."""
        from capctl import __version__
        from capctl.store import migrate

        with self.engine.connect() as conn:
            self._locked(conn)
            if not inspect(conn).has_table("schema_info"):
                self.created = True
                Base.metadata.create_all(conn)
                conn.execute(SchemaInfo.__table__.insert().values(id=1, version=SCHEMA_VERSION, created_at=utcnow(),
                                                                  capctl_version=__version__))
                migrate.stamp(conn, "head")
            conn.commit()

    def _upgrade(self) -> None:
        """Bring an older schema to head by its Alembic revisions, in one transaction that holds the
        database's write lock (a concurrent opener waits, then finds it upgraded)."""
        from capctl.store import migrate

        with self.engine.connect() as conn:
            self._locked(conn)
            version = conn.execute(select(SchemaInfo.version).where(SchemaInfo.id == 1)).scalar_one()
            migrate.upgrade(conn, version)
            conn.commit()

    @contextmanager
    def session(self) -> Iterator[Session]:
        s = self._sessions()
        try:
            yield s
            s.commit()
        except DBAPIError as exc:
            s.rollback()
            mapped = _db_error(self, exc)
            if mapped is exc:
                raise
            raise mapped from exc
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    def dispose(self) -> None:
        self.engine.dispose()


def _reason(exc: DBAPIError) -> str:
    return str(exc.orig).strip().splitlines()[0] if exc.orig is not None else str(exc).splitlines()[0]


def _db_error(store: Store, exc: DBAPIError) -> Exception:
    """A database error that the user must act on, as one line; any other one unchanged."""
    why = _reason(exc)
    low = why.lower()
    if "readonly" in low or "read-only" in low or "read only" in low:
        return UserError(f"the database {store.url} is read-only: this command writes to it (only runs, status, "
                         "report, plot and experiments read a read-only database)")
    if "malformed" in low or "not a database" in low:
        return UserError(f"the database {store.url} is damaged ({why}): restore it from a copy")
    if "unable to open database file" in low or "disk i/o error" in low:
        return CapctlError(f"cannot use the database {store.url}: {why}")
    return exc


def _upgradable(version: int) -> bool:
    """Whether a migration starts from schema ``version`` (a revision brings a database to it)."""
    from capctl.store import migrate

    return migrate.revision_of(version) is not None


def _connect_read_only(path: Path) -> sqlite3.Connection:
    """A read-only connection; where SQLite cannot share the file's WAL index (a read-only directory
    without it), the file is read as immutable, which needs its write-ahead log folded in."""
    base = f"file:{quote(str(path.resolve()))}?mode=ro"
    con = sqlite3.connect(base, uri=True, timeout=30, check_same_thread=False)
    try:
        con.execute("SELECT count(*) FROM sqlite_master").fetchone()
        return con
    except sqlite3.OperationalError:
        con.close()
    wal = Path(f"{path}-wal")
    if wal.exists() and wal.stat().st_size > 0:
        raise UserError(f"the read-only database {path} has changes in {wal.name} that SQLite can only read where "
                        "the directory is writable: copy the directory somewhere writable and read it there")
    return sqlite3.connect(base + "&immutable=1", uri=True, timeout=30, check_same_thread=False)


#: how long a new connection retries switching a database to WAL while others hold it (seconds)
WAL_SWITCH_WAIT_S = 30.0


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    _set_wal(cur)
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()


def _set_wal(cur) -> None:
    """Switch to WAL, retrying while another connection holds the file. Switching a new database's
    journal mode needs its exclusive lock, and SQLite answers "database is locked" at once, without
    the busy timeout, to a connection that reads while another takes that lock (five processes
    opening one new database: about 3 in 100 failed); WAL is then set by whichever won."""
    deadline = time.monotonic() + WAL_SWITCH_WAIT_S
    while True:
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.02 + 0.08 * random.random())


def _sqlite_pragmas_ro(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()
