"""Schema migrations by Alembic (docs/results-db.md, Migrations), on real SQLite files (and a real
PostgreSQL cluster where one can start).

``tests/data/schema2/`` is a results directory made by the code before migrations were Alembic's
(main at fbf4144: ``capctl train expert --exp 1 --profile smoke``, ``capctl evaluate --exp 1
--controller pd --profile smoke``, ``capctl queue --exp 2 --profile smoke``): schema version 2, no
``alembic_version``; three runs, their curves, per-state results and artifact rows, six jobs, and
the two evaluations' traces (the models' files, 3 MB each, are left out). The tests open copies.
"""

from __future__ import annotations

import multiprocessing
import shutil
import sqlite3
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from typer.testing import CliRunner

from capctl.cli import app
from capctl.store import migrate, repo
from capctl.store.db import Store
from capctl.store.models import SCHEMA_VERSION, Base

FIXTURE = Path(__file__).parent / "data" / "schema2"
_TABLES = ("experiments", "runs", "artifacts", "metrics", "eval_results", "jobs", "job_deps")


def _copy(tmp_path: Path, name: str = "r") -> Path:
    d = tmp_path / name
    shutil.copytree(FIXTURE, d)
    return d


def _rows(db: Path) -> dict[str, list[tuple]]:
    con = sqlite3.connect(db)
    try:
        names = {r[0] for r in con.execute("select name from sqlite_master where type = 'table'")}
        return {t: sorted(con.execute(f"select * from {t}")) for t in _TABLES if t in names}
    finally:
        con.close()


def _tables(db: Path) -> set[str]:
    con = sqlite3.connect(db)
    try:
        return {r[0] for r in con.execute("select name from sqlite_master where type = 'table'")}
    finally:
        con.close()


def _alembic_revision(db: Path) -> str | None:
    con = sqlite3.connect(db)
    try:
        return con.execute("select version_num from alembic_version").fetchone()[0]
    except sqlite3.OperationalError:  # no such table
        return None
    finally:
        con.close()


def _to_schema_1(db: Path) -> None:
    """What a database of schema version 1 was: the same runs, no queue tables."""
    con = sqlite3.connect(db)
    con.executescript("drop table job_deps; drop table jobs; update schema_info set version = 1;")
    con.commit()
    con.close()


# ------------------------------------------------------------------------------------ the revisions
def test_head_is_this_schema_version_and_every_version_has_its_revision():
    assert migrate.head() == migrate.revision_of(SCHEMA_VERSION)
    assert [migrate.revision_of(v) for v in range(1, SCHEMA_VERSION + 1)] == ["0001", "0002"]
    assert migrate.revision_of(SCHEMA_VERSION + 1) is None and migrate.revision_of(0) is None


def _from_nothing(url: str) -> sa.engine.Engine:
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        command.upgrade(migrate.config(conn), "head")
    return engine


def test_the_revisions_from_nothing_make_the_models_schema(tmp_path):
    """Alembic's own comparison finds no difference between the revisions' schema and the models'."""
    engine = _from_nothing(f"sqlite:///{tmp_path / 'm.db'}")
    try:
        with engine.connect() as conn:
            assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
            assert conn.execute(sa.text("select version from schema_info")).scalar() == SCHEMA_VERSION
    finally:
        engine.dispose()
    st = Store(f"sqlite:///{tmp_path / 'm.db'}", results_dir=tmp_path)  # and capctl opens it as its own
    st.dispose()


def test_a_new_database_is_created_at_head(tmp_path):
    Store(f"sqlite:///{tmp_path / 'n.db'}", results_dir=tmp_path).dispose()
    assert _alembic_revision(tmp_path / "n.db") == migrate.head()


# ------------------------------------------------------------------------------------ today's databases
def test_a_database_of_before_alembic_opens_as_it_is_and_is_not_written(tmp_path):
    """Today's schema (2) without ``alembic_version``: at head already, read and written as ever; opening
    it changes no byte (a bundle read in place stays as shipped)."""
    d = _copy(tmp_path)
    before = (d / "capctl.db").read_bytes()
    st = Store(f"sqlite:///{d / 'capctl.db'}", results_dir=d)
    try:
        runs = repo.list_runs(st)
        assert [(r.id, r.kind, r.status) for r in runs] == [(1, "expert", "finished"), (2, "evaluation", "finished"),
                                                              (3, "evaluation", "finished")]
        ev = repo.get_run(st, 3)
        assert len(ev.evaluations) == 6 and [a.kind for a in ev.artifacts] == ["trace"]
        assert repo.verified_artifact_path(st, ev.artifacts[0]).is_file()
    finally:
        st.dispose()
    assert (d / "capctl.db").read_bytes() == before and _alembic_revision(d / "capctl.db") is None


def test_capctl_runs_and_report_read_a_database_of_before_alembic(tmp_path, repo_cwd):
    d = _copy(tmp_path)
    r = CliRunner().invoke(app, ["--results", str(d), "runs"])
    assert r.exit_code == 0, r.output
    assert "exp01__sac" not in r.output and "sac refined" in r.output and "eval pd" in r.output
    r = CliRunner().invoke(app, ["--results", str(d), "report", "--baseline", "--profile", "smoke"])
    assert r.exit_code == 0, r.output
    assert "PD " in r.output and "expert " in r.output and "-/3" in r.output and "1/2" in r.output
    r = CliRunner().invoke(app, ["--results", str(d), "status"])
    assert r.exit_code == 0 and "imitate" in r.output, r.output


def test_schema_1_is_stamped_and_upgraded_keeping_every_row(tmp_path):
    d = _copy(tmp_path)
    db = d / "capctl.db"
    before = _rows(db)
    _to_schema_1(db)
    st = Store(f"sqlite:///{db}", results_dir=d)
    try:
        hashes = {r.id: (r.config_hash, repo.config_hash(r.config)) for r in repo.list_runs(st)}
        arts = {r.id: [(a.kind, a.path, a.sha256) for a in repo.get_run(st, r.id).artifacts]
                for r in repo.list_runs(st)}
    finally:
        st.dispose()
    assert _alembic_revision(db) == migrate.head() and {"jobs", "job_deps"} <= _tables(db)
    after = _rows(db)
    assert {t: v for t, v in after.items() if t not in ("jobs", "job_deps")} == \
        {t: v for t, v in before.items() if t not in ("jobs", "job_deps")}
    assert after["jobs"] == [] and all(stored == made for stored, made in hashes.values()) and len(hashes) == 3
    assert arts[1] and all(k == "trace" for k, _, _ in arts[2] + arts[3])
    assert sqlite3.connect(db).execute("select version from schema_info").fetchone() == (SCHEMA_VERSION,)


def _open(path: str, go, q) -> None:
    go.wait()
    try:
        st = Store(f"sqlite:///{path}", results_dir=str(Path(path).parent))
        q.put(len(repo.list_runs(st)))
        st.dispose()
    except Exception as exc:
        q.put(repr(exc))


def test_five_commands_open_an_old_database_at_once(tmp_path):
    """The upgrade holds the database's write lock: the others wait and find it upgraded."""
    ctx = multiprocessing.get_context("fork")
    for k in range(2):
        d = _copy(tmp_path, f"r{k}")
        _to_schema_1(d / "capctl.db")
        go, q = ctx.Event(), ctx.Queue()
        procs = [ctx.Process(target=_open, args=(str(d / "capctl.db"), go, q)) for _ in range(5)]
        for p in procs:
            p.start()
        go.set()
        for p in procs:
            p.join(timeout=120)
        assert [q.get(timeout=5) for _ in procs] == [3] * 5
        assert _alembic_revision(d / "capctl.db") == migrate.head()


# ------------------------------------------------------------------------------------ a schema change to come
_FUTURE = '''
import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None
schema_version = 3


def upgrade():
    op.add_column("runs", sa.Column("note", sa.Text(), nullable=True))
    op.execute(sa.text("UPDATE runs SET note = 'migrated'"))
    op.execute(sa.text("UPDATE schema_info SET version = :v").bindparams(v=schema_version))
'''


def test_a_new_revision_upgrades_todays_databases_keeping_every_row(tmp_path, monkeypatch):
    """What the next schema change does to a database of today's code: stamped at 0002 (it has no
    revision recorded), upgraded to 0003, every row kept."""
    import capctl.store.db as db

    migrations = tmp_path / "migrations"
    shutil.copytree(migrate.MIGRATIONS_DIR, migrations, ignore=shutil.ignore_patterns("__pycache__"))
    (migrations / "versions" / "0003_future.py").write_text(_FUTURE)
    monkeypatch.setattr(migrate, "MIGRATIONS_DIR", migrations)
    monkeypatch.setattr(db, "SCHEMA_VERSION", 3)
    d = _copy(tmp_path)
    before = _rows(d / "capctl.db")
    st = Store(f"sqlite:///{d / 'capctl.db'}", results_dir=d)
    try:
        assert len(repo.list_runs(st)) == 3
    finally:
        st.dispose()
    assert _alembic_revision(d / "capctl.db") == "0003"
    con = sqlite3.connect(d / "capctl.db")
    assert con.execute("select version from schema_info").fetchone() == (3,)
    assert {r[0] for r in con.execute("select note from runs")} == {"migrated"}
    con.close()
    after = _rows(d / "capctl.db")
    assert [r[:-1] for r in after["runs"]] == before["runs"]  # the same rows, and the new column
    assert {t: v for t, v in after.items() if t != "runs"} == {t: v for t, v in before.items() if t != "runs"}


# ------------------------------------------------------------------------------------ PostgreSQL
def test_the_revisions_make_the_models_schema_on_postgres(pg_url):
    admin = sa.create_engine(pg_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(sa.text("DROP DATABASE IF EXISTS migrations"))
        c.execute(sa.text("CREATE DATABASE migrations"))
    admin.dispose()
    url = pg_url.replace("/postgres?", "/migrations?")
    engine = _from_nothing(url)
    try:
        with engine.connect() as conn:
            assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
    finally:
        engine.dispose()
    st = Store(url, results_dir=".")
    st.dispose()
