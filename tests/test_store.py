"""The results database: a real SQLite file in a temp dir."""

from __future__ import annotations

import sqlite3

import pytest

from capctl.errors import CapctlError, UserError
from capctl.store import repo
from capctl.store.db import Store
from capctl.store.models import SCHEMA_VERSION


@pytest.fixture
def store(tmp_path):
    s = Store(f"sqlite:///{tmp_path / 'r.db'}", results_dir=tmp_path)
    yield s
    s.dispose()


def _run(store, **kw):
    eid = repo.ensure_experiment(store, "1", 1, "default", "baseline", [])
    args = dict(name="t", kind="expert", experiment_id=eid, config={"a": 1}, versions={"x": "1"}, git_commit=None)
    args.update(kw)
    return repo.create_run(store, **args)


def test_sqlite_wal_foreign_keys_and_schema_version(store, tmp_path):
    with store.engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    con = sqlite3.connect(tmp_path / "r.db")
    assert con.execute("select version from schema_info").fetchone() == (SCHEMA_VERSION,)
    con.close()


def test_schema_version_is_checked(tmp_path):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    Store(url, results_dir=tmp_path).dispose()
    con = sqlite3.connect(tmp_path / "r.db")
    con.execute("update schema_info set version = 999")
    con.commit()
    con.close()
    with pytest.raises(UserError, match="schema version 999"):
        Store(url, results_dir=tmp_path)


def test_foreign_database_refused(tmp_path):
    con = sqlite3.connect(tmp_path / "other.db")
    con.execute("create table t (x)")
    con.commit()
    con.close()
    with pytest.raises(UserError, match="not a capctl database"):
        Store(f"sqlite:///{tmp_path / 'other.db'}", results_dir=tmp_path)


def test_bad_url():
    with pytest.raises(UserError, match="not a database URL"):
        Store("no-such-scheme", results_dir=".")


def test_run_lifecycle_and_metrics(store):
    rid = _run(store)
    repo.add_metrics(store, rid, [(10, "train/episode_reward", 1.5), (20, "train/episode_reward", 2.5)])
    repo.finish_run(store, rid, 20)
    run = repo.get_run(store, rid)
    assert run.status == "finished" and run.ended_at is not None and run.timesteps_done == 20
    assert repo.metrics_of(store, rid, "train/episode_reward") == [(10, "train/episode_reward", 1.5),
                                                                    (20, "train/episode_reward", 2.5)]
    assert repo.find_run(store, repo.config_hash({"a": 1}), "expert", ["finished"]).id == rid
    assert repo.find_run(store, repo.config_hash({"a": 2}), "expert", ["finished"]) is None


def test_artifact_sha256_is_checked_before_loading(store, tmp_path):
    rid = _run(store)
    f = tmp_path / "runs" / "m.zip"
    f.parent.mkdir()
    f.write_bytes(b"model")
    aid = repo.add_artifact(store, rid, "model", f)
    art = repo.latest_artifact(store, rid, "model")
    assert art.id == aid and art.path == "runs/m.zip" and art.size == 5
    assert repo.verified_artifact_path(store, art) == tmp_path / "runs" / "m.zip"
    f.write_bytes(b"tampered")
    with pytest.raises(CapctlError, match="changed since it was recorded"):
        repo.verified_artifact_path(store, art)
    f.unlink()
    with pytest.raises(CapctlError, match="missing"):
        repo.verified_artifact_path(store, art)
    outside = tmp_path.parent / "outside.bin"
    outside.write_bytes(b"x")
    with pytest.raises(CapctlError, match="not under the results directory"):
        repo.add_artifact(store, rid, "model", outside)


def test_stale_runs_by_heartbeat_and_by_dead_pid(store):
    import subprocess
    import sys

    old = _run(store)
    repo.heartbeat(store, old)
    assert repo.mark_stale_runs(store, stale_after_s=3600) == []
    assert repo.mark_stale_runs(store, stale_after_s=0.0) == [old]
    assert repo.get_run(store, old).status == "stale"
    # a run whose process on this host is gone is stale at once
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    rid = _run(store)
    from sqlalchemy import update

    from capctl.store.models import Run

    with store.session() as s:
        s.execute(update(Run).where(Run.id == rid).values(pid=p.pid))
    assert repo.mark_stale_runs(store) == [rid]
    assert "is gone" in repo.get_run(store, rid).error


def test_schema_1_is_migrated_to_2(tmp_path):
    """A database made before the queue existed gains its tables and keeps its rows."""
    import sqlalchemy as sa

    from capctl.store.models import Base, Job, JobDep

    url = f"sqlite:///{tmp_path / 'old.db'}"
    engine = sa.create_engine(url)
    old_tables = [t for t in Base.metadata.sorted_tables if t.name not in (Job.__tablename__, JobDep.__tablename__)]
    Base.metadata.create_all(engine, tables=old_tables)
    with engine.begin() as c:
        c.execute(sa.text("insert into schema_info (id, version, created_at, capctl_version) "
                          "values (1, 1, '2026-01-01 00:00:00', '0.1.0')"))
        c.execute(sa.text("insert into experiments (key, number, variant, description, perturbations) "
                          "values ('1', 1, 'default', 'baseline', '[]')"))
    engine.dispose()
    s = Store(url, results_dir=tmp_path)
    try:
        with s.engine.connect() as c:
            assert c.execute(sa.text("select version from schema_info")).scalar() == SCHEMA_VERSION
            assert c.execute(sa.text("select count(*) from experiments")).scalar() == 1
            assert c.execute(sa.text("select count(*) from jobs")).scalar() == 0
    finally:
        s.dispose()


def _race(url: str, results: str, what: str, key: str, barrier, out) -> None:
    """One of two processes that make the same row at the same instant (a child of the test)."""
    from capctl.store import jobs

    st = Store(url, results_dir=results)
    barrier.wait()
    try:
        if what == "experiment":
            out.put(repo.ensure_experiment(st, key, 1, "default", "baseline", []))
        else:
            out.put(jobs.add_job(st, key, "expert", "1", "expert", {"exp": "1"})[0])
    except Exception as exc:  # the test prints what the losing process raised
        out.put(f"{type(exc).__name__}: {exc}".splitlines()[0])
    finally:
        st.dispose()


@pytest.mark.parametrize("what", ["experiment", "job"])
def test_two_processes_making_the_same_row_at_once_both_get_it(store, tmp_path, what):
    """The two workers of ``capctl run`` on a fresh database start their first runs of an experiment
    at the same instant: both find no experiment row, both insert it, and the loser's unique key
    failed its job, which cost an attempt (CI of session 28: a job handed back with attempts 1).
    Released together by a barrier, 12 times; before the fix nearly every round lost one process."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    for i in range(12):
        barrier, out = ctx.Barrier(2), ctx.Queue()
        procs = [ctx.Process(target=_race, args=(store.url, str(tmp_path), what, f"k{i}", barrier, out))
                 for _ in range(2)]
        for p in procs:
            p.start()
        got = [out.get(timeout=60), out.get(timeout=60)]
        for p in procs:
            p.join(timeout=60)
        assert isinstance(got[0], int) and got[0] == got[1], got  # one row, and both processes have its id


def test_an_attempt_is_handed_back_only_by_its_holder_and_never_below_zero(store):
    """``hand_back`` (a worker stopped on purpose) and ``requeue`` (a dead worker's job) are one
    statement: the job goes back queued with its attempt uncounted only while the named worker holds
    it; another worker's call, or a second one, changes nothing; a counted requeue keeps the attempt."""
    from capctl.store import jobs

    jid, _ = jobs.add_job(store, "k", "expert", "1", "expert", {"exp": "1"})
    assert jobs.take(store, jid, "w1").attempts == 1
    jobs.hand_back(store, jid, "w2", "not w2's")
    assert jobs.get_job(store, jid).status == "running"
    jobs.hand_back(store, jid, "w1", "stopped")
    job = jobs.get_job(store, jid)
    assert (job.status, job.worker, job.attempts, job.error) == ("queued", None, 0, "stopped")
    jobs.hand_back(store, jid, "w1", "again")  # no longer running: nothing changes
    assert jobs.get_job(store, jid).error == "stopped"
    jobs.take(store, jid, "w1")
    assert jobs.requeue(store, jid, "w1", "queued", "dead", counted=True)
    assert jobs.get_job(store, jid).attempts == 1
    jobs.take(store, jid, "w3")
    assert not jobs.requeue(store, jid, "w1", "queued", "dead")  # w3 holds it now
    assert jobs.requeue(store, jid, "w3", "failed", "dead", counted=False)
    job = jobs.get_job(store, jid)
    assert (job.status, job.attempts) == ("failed", 1) and job.finished_at is not None
