"""The queue's tables (``jobs``, ``job_deps``): every read and write of :mod:`capctl.queue`.

A claim is one ``UPDATE jobs SET status = 'running' ... WHERE id = ? AND status = 'queued'``: the
database changes one row or none, on SQLite and PostgreSQL alike, so at most one worker gets each
job (:func:`take`). Every change of a running job is conditioned the same way on the worker that
holds it (``worker``), so a worker whose job was handed back records nothing more for it. Jobs come
out as detached rows (:class:`~capctl.store.models.Job`): read their attributes, never write them.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from sqlalchemy import and_, case, delete, exists, func, select, update
from sqlalchemy.orm import aliased

from capctl.store.db import Store, retry_on_conflict, utcnow
from capctl.store.models import Job, JobDep, Run

__all__ = [
    "add_job", "get_job", "all_jobs", "running_jobs", "queued_ids", "ready_ids", "take", "requeue", "set_worker",
    "heartbeat", "finish", "fail", "hand_back", "status_counts", "failed_dependencies", "queued_dependencies",
    "dependency_run_ids", "dependents", "remove_queued", "found_done",
]


# ------------------------------------------------------------------------------------ adding, reading
def add_job(store: Store, key: str, stage: str, experiment: str, label: str, spec: dict[str, Any],
            deps: Sequence[int] = (), max_attempts: int = 3, done_run: int | None = None,
            makes: str | None = None) -> tuple[int, bool]:
    """Queue a job under ``key`` (or find the one of that key); ``(id, created)``. ``done_run`` adds it as done.

    ``makes``: the config hash of the run the job makes now, where the queue knows it (an expert's, an
    evaluation's). A job of ``key`` that is done with a run of another config (the matrix changed
    under it: an experiment's budget, a horizon) is not what the arguments ask for any more: the job
    of this config is queued (or found) under a key of its own, ``key`` and ``makes`` together, and
    the jobs that depend on it follow, since a job's key holds its dependencies' ids. A queued or
    running job of ``key`` makes what the matrix says when it runs, so it is the one. Two ``capctl
    queue`` at once that both add it: the one that loses the race on the key finds the other's job."""
    def once() -> tuple[int, bool]:
        k = key
        with store.session() as s:
            old = s.execute(select(Job.id, Job.status, Run.config_hash).outerjoin(Run, Run.id == Job.run_id)
                            .where(Job.key == k)).first()
            if (old is not None and makes is not None and old.status == "done"
                    and old.config_hash not in (None, makes)):
                k = hashlib.sha256(f"{k}:{makes}".encode()).hexdigest()
                old = s.execute(select(Job.id).where(Job.key == k)).first()
            if old is not None:
                return old.id, False
            now = utcnow()
            job = Job(key=k, stage=stage, experiment=experiment, label=label, spec=spec, max_attempts=max_attempts,
                      status="done" if done_run else "queued", run_id=done_run, created_at=now,
                      finished_at=now if done_run else None)
            s.add(job)
            s.flush()
            for d in deps:
                s.add(JobDep(job_id=job.id, depends_on=d))
            return job.id, True

    return retry_on_conflict(once)


def found_done(store: Store, job_id: int, run_id: int) -> bool:
    """A queued job whose run is stored after all (imported, or trained outside the queue): done with
    ``run_id``, as a worker that claimed it would find it. Only while it is queued (a job a worker
    holds is left to it); whether it changed."""
    with store.session() as s:
        got = s.execute(update(Job).where(Job.id == job_id, Job.status == "queued").values(
            status="done", run_id=run_id, finished_at=utcnow(), error=None))
        return got.rowcount == 1


def get_job(store: Store, job_id: int) -> Job | None:
    with store.session() as s:
        return s.get(Job, job_id)


def all_jobs(store: Store) -> list[Job]:
    with store.session() as s:
        return list(s.scalars(select(Job).order_by(Job.id)))


def running_jobs(store: Store) -> list[Job]:
    with store.session() as s:
        return list(s.scalars(select(Job).where(Job.status == "running").order_by(Job.id)))


def queued_ids(store: Store) -> list[int]:
    with store.session() as s:
        return list(s.scalars(select(Job.id).where(Job.status == "queued")))


def done_run_ids(store: Store) -> set[int]:
    """The runs the done jobs made (or found already finished: an imported run)."""
    with store.session() as s:
        return set(s.scalars(select(Job.run_id).where(Job.status == "done", Job.run_id.is_not(None))))


def ready_ids(store: Store, stages: Iterable[str] | None = None, limit: int = 20,
              first: Sequence[str] = ()) -> list[int]:
    """The oldest queued jobs (of these stages) whose dependencies are all done, oldest first; jobs
    of the stages in ``first`` come before the others, in that order of stages."""
    dep = aliased(Job)
    not_done = exists().where(JobDep.job_id == Job.id, JobDep.depends_on == dep.id, dep.status != "done")
    q = select(Job.id).where(Job.status == "queued", ~not_done)
    if first:
        q = q.order_by(case({s: i for i, s in enumerate(first)}, value=Job.stage, else_=len(first)))
    q = q.order_by(Job.id)
    if stages is not None:
        q = q.where(Job.stage.in_(list(stages)))
    with store.session() as s:
        return list(s.scalars(q.limit(limit)))


def dependency_run_ids(store: Store, job_id: int) -> list[int | None]:
    """The run ids of the jobs ``job_id`` depends on (None for one that has none yet)."""
    with store.session() as s:
        return list(s.scalars(select(Job.run_id).join(JobDep, JobDep.depends_on == Job.id)
                              .where(JobDep.job_id == job_id)))


# ------------------------------------------------------------------------------------ holding a job
def take(store: Store, job_id: int, worker: str, want: Callable[[Job], bool] | None = None) -> Job | None:
    """Atomically mark a queued job running for ``worker`` (None if another worker got it first, or
    ``want`` refuses it)."""
    with store.session() as s:
        if want is not None:
            job = s.get(Job, job_id)
            if job is None or job.status != "queued" or not want(job):
                return None
        now = utcnow()
        got = s.execute(update(Job).where(Job.id == job_id, Job.status == "queued").values(
            status="running", worker=worker, claimed_at=now, heartbeat_at=now, attempts=Job.attempts + 1))
        return s.get(Job, job_id) if got.rowcount == 1 else None


def requeue(store: Store, job_id: int, worker: str | None, status: str, error: str, counted: bool = True) -> bool:
    """A running job taken from its worker: ``status`` (queued again, or failed) with ``error``, only
    while ``worker`` (if given) still holds it; whether it did. ``counted=False``: its attempt is not
    counted (it made progress, or was stopped on purpose: :func:`hand_back`). The one place an
    attempt is handed back, in one statement."""
    values = dict(status=status, worker=None, finished_at=utcnow() if status == "failed" else None, error=error)
    if not counted:
        values["attempts"] = case((Job.attempts > 0, Job.attempts - 1), else_=0)
    with store.session() as s:
        got = s.execute(update(Job).where(*_held(job_id, worker), Job.status == "running").values(**values))
        return got.rowcount == 1


def set_worker(store: Store, job_id: int, worker: str) -> Job | None:
    """Make ``worker`` the holder of a running job; the job's row after."""
    with store.session() as s:
        s.execute(update(Job).where(Job.id == job_id, Job.status == "running").values(
            worker=worker, heartbeat_at=utcnow()))
        return s.get(Job, job_id)


def _held(job_id: int, worker: str | None):
    """The job's row while ``worker`` (if given) still holds it: a worker whose job was handed back
    records nothing more for it."""
    q = (Job.id == job_id,)
    return q if worker is None else (*q, Job.status == "running", Job.worker == worker)


def heartbeat(store: Store, job_id: int, worker: str | None = None) -> None:
    with store.session() as s:
        s.execute(update(Job).where(*_held(job_id, worker), Job.status == "running").values(heartbeat_at=utcnow()))


def finish(store: Store, job_id: int, run_id: int | None, worker: str | None = None) -> None:
    with store.session() as s:
        s.execute(update(Job).where(*_held(job_id, worker)).values(status="done", run_id=run_id,
                                                                    finished_at=utcnow(), error=None))


def fail(store: Store, job_id: int, error: str, worker: str | None = None) -> str:
    """Record a failure: back to the queue while attempts remain, else failed. The new status."""
    with store.session() as s:
        job = s.get(Job, job_id)
        if worker is not None and (job.status != "running" or job.worker != worker):
            return job.status  # handed back meanwhile: the job is no longer this worker's
        status = "queued" if job.attempts < job.max_attempts else "failed"
        job.status, job.error, job.worker = status, error, None
        if status == "failed":
            job.finished_at = utcnow()
        return status


def hand_back(store: Store, job_id: int, worker: str | None, why: str) -> None:
    """A job its worker stops on purpose (SIGTERM, Ctrl-C): queued again at once, its attempt not counted."""
    requeue(store, job_id, worker, "queued", why, counted=False)


def dependents(store: Store, job_ids: Iterable[int]) -> dict[int, str]:
    """{job id: status} of the jobs that depend on any of ``job_ids``, directly or through others."""
    out: dict[int, str] = {}
    frontier = set(job_ids)
    with store.session() as s:
        while frontier:
            rows = s.execute(select(Job.id, Job.status).join(JobDep, JobDep.job_id == Job.id)
                             .where(JobDep.depends_on.in_(sorted(frontier)))).all()
            frontier = {jid for jid, _ in rows if jid not in out}
            out.update({jid: st for jid, st in rows})
    return out


def remove_queued(store: Store, job_ids: Iterable[int]) -> list[int]:
    """Delete these jobs and their dependency rows in one transaction, only if every one of them is
    still queued; the ids removed (none when one was claimed or changed meanwhile). The first
    statement writes, so that SQLite takes its write lock at once (waiting for a worker's write)."""
    ids = sorted(set(job_ids))
    if not ids:
        return []
    with store.session() as s:  # the dependency rows first: they reference the jobs
        s.execute(delete(JobDep).where(JobDep.job_id.in_(ids) | JobDep.depends_on.in_(ids)))
        got = s.execute(delete(Job).where(Job.id.in_(ids), Job.status == "queued"))
        if got.rowcount != len(ids):
            s.rollback()
            return []
        return ids


# ------------------------------------------------------------------------------------ the queue's state
def status_counts(store: Store) -> dict[str, dict[str, int]]:
    """{stage: {status: count}} of the stages that have jobs."""
    out: dict[str, dict[str, int]] = {}
    with store.session() as s:
        for stage, status, n in s.execute(select(Job.stage, Job.status, func.count()).group_by(Job.stage, Job.status)):
            out.setdefault(stage, {})[status] = int(n)
    return out


def failed_dependencies(store: Store) -> list[tuple[int, int, str, str | None]]:
    """(queued job, its failed dependency, that one's label and error) for every such pair."""
    dep = aliased(Job)
    with store.session() as s:
        return [tuple(r) for r in s.execute(
            select(Job.id, dep.id, dep.label, dep.error).join(JobDep, JobDep.job_id == Job.id)
            .join(dep, and_(dep.id == JobDep.depends_on, dep.status == "failed")).where(Job.status == "queued"))]


def queued_dependencies(store: Store) -> list[tuple[int, int]]:
    """(queued job, a job it depends on) for every dependency of a queued job."""
    with store.session() as s:
        return [tuple(r) for r in s.execute(select(JobDep.job_id, JobDep.depends_on)
                                            .join(Job, Job.id == JobDep.job_id).where(Job.status == "queued"))]
