"""The same schema on a real PostgreSQL server (a throwaway cluster on a unix socket).

Skipped, with the reason, where no PostgreSQL server binaries or psycopg are installed.
"""

from __future__ import annotations

import pytest

from capctl.store import repo
from capctl.store.db import Store

psycopg = pytest.importorskip("psycopg", reason="psycopg is not installed (pip install -e '.[test]')")


def test_schema_and_repository_on_postgres(pg_url, tmp_path):
    s = Store(pg_url, results_dir=tmp_path)
    try:
        eid = repo.ensure_experiment(s, "1", 1, "default", "baseline", [])
        rid = repo.create_run(s, name="t", kind="expert", experiment_id=eid, config={"k": [1, 2]},
                              versions={"torch": "x"}, git_commit="abc", seed=0, total_timesteps=10)
        repo.add_metrics(s, rid, [(1, "train/episode_reward", -1.0), (2, "train/episode_reward", 2.0)])
        f = tmp_path / "a.bin"
        f.write_bytes(b"abc")
        repo.add_artifact(s, rid, "model", f, step=2)
        repo.add_eval_results(s, rid, [{"state_index": i, "initial_error_deg": 1.0, "rms_deg": 1.0,
                                        "duty_cycle": 1.0, "max_deg": 2.0, "min_deg": 0.5, "episode_return": 0.0,
                                        "rate_limit_exceeded_s": None} for i in range(6)])
        repo.finish_run(s, rid, 2)
        assert repo.mark_stale_runs(s, stale_after_s=0) == []
        r = repo.get_run(s, rid)
        assert r.status == "finished" and r.config == {"k": [1, 2]} and len(r.evaluations) == 6
        assert repo.metric_summary(s, rid) == [("train/episode_reward", 2, 2.0)]
        assert repo.find_run(s, repo.config_hash({"k": [1, 2]}), "expert", ["finished"]).id == rid
    finally:
        s.dispose()
    # reopening checks the recorded schema version
    Store(pg_url, results_dir=tmp_path).dispose()


def test_claims_are_atomic_on_postgres(pg_url, tmp_path):
    """Workers sharing one PostgreSQL database never get the same job."""
    import threading

    from capctl import queue

    s = Store(pg_url, results_dir=tmp_path)
    try:
        ids = {queue.add_job(s, "evaluate", "1", f"job {i}", {"exp": "1", "i": i, "controller": "pd"})[0]
               for i in range(40)}
        got: dict[str, list[int]] = {}

        def worker(name: str) -> None:
            own = Store(pg_url, results_dir=tmp_path)
            try:
                mine = got.setdefault(name, [])
                while (job := queue.claim(own, name)) is not None:
                    mine.append(job.id)
            finally:
                own.dispose()

        threads = [threading.Thread(target=worker, args=(f"w{k}",)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        claimed = [j for js in got.values() for j in js]
        assert sorted(claimed) == sorted(ids)  # every job claimed, none twice
        assert {j.status for j in queue.jobs(s) if j.id in ids} == {"running"}
    finally:
        s.dispose()


def _fresh_database(pg_url: str, name: str) -> str:
    """A new, empty database on the test cluster; its URL."""
    from sqlalchemy import create_engine, text

    eng = create_engine(pg_url, isolation_level="AUTOCOMMIT")
    try:
        with eng.connect() as c:
            c.execute(text(f"DROP DATABASE IF EXISTS {name}"))
            c.execute(text(f"CREATE DATABASE {name}"))
    finally:
        eng.dispose()
    return pg_url.replace("/postgres?", f"/{name}?")


@pytest.mark.slow  # 30-50 s of real kills and recoveries: run with -m slow
def test_killed_workers_jobs_resume_on_another_host_on_postgres(pg_url, tmp_path):
    """Issue 22 on PostgreSQL, the documented multi-machine set-up: the expert's worker on host A and
    then the learner's worker on host B are SIGKILLed after a checkpoint; each job is handed back
    and its run resumed on the other host: one finished run per config, the killed runs' steps kept."""
    from recovery import two_host_recovery

    url = _fresh_database(pg_url, "recovery")
    results = tmp_path / "results"
    s = Store(url, results_dir=results)
    try:
        two_host_recovery(s, results, db=url)
    finally:
        s.dispose()


def test_schema_is_created_once_by_concurrent_openers_on_postgres(pg_url, tmp_path):
    """Two commands opening a new database at once: the schema is created once (an advisory lock)."""
    import threading

    url = _fresh_database(pg_url, "concurrent")
    errors: list[BaseException] = []
    go = threading.Barrier(5)

    def open_it() -> None:
        go.wait()
        try:
            Store(url, results_dir=tmp_path).dispose()
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=open_it) for _ in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert errors == []
