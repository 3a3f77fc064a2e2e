"""Who holds which job: atomic claims, heartbeats, outcomes, and jobs of dead workers handed back."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

from sqlalchemy import exists, select, update
from sqlalchemy.orm import aliased

from capctl.errors import UserError
from capctl.store import repo
from capctl.store.db import Store, utcnow
from capctl.store.models import Job, JobDep

JOB_STALE_AFTER_S = 120.0
HEARTBEAT_S = 10.0
#: ``stale_after_s`` must span this many heartbeats: a live job must never look dead between two
STALE_HEARTBEATS = 3


def check_timing(stale_after_s: float, heartbeat_s: float = HEARTBEAT_S) -> None:
    """Refuse a heartbeat / hand-back pair under which a live job would look dead (and run twice)."""
    if not (math.isfinite(heartbeat_s) and heartbeat_s > 0):
        raise UserError(f"the heartbeat interval must be a finite number of seconds > 0, got {heartbeat_s:g}")
    if not math.isfinite(stale_after_s) or stale_after_s < STALE_HEARTBEATS * heartbeat_s:
        raise UserError(f"a stale-after of {stale_after_s:g} s is too short: a job heartbeats every {heartbeat_s:g} s, "
                        f"so a running job would look dead between heartbeats and run twice; use at least "
                        f"{STALE_HEARTBEATS * heartbeat_s:g} s ({STALE_HEARTBEATS} heartbeats)")


def dead_jobs(store: Store, stale_after_s: float = JOB_STALE_AFTER_S) -> list[tuple[Job, str]]:
    """Running jobs whose worker is dead (:func:`capctl.store.repo.dead_reason`), with why."""
    now = utcnow()
    with store.session() as s:
        running = list(s.scalars(select(Job).where(Job.status == "running").order_by(Job.id)))
    out = []
    for job in running:
        host, pid = repo.parse_process(job.worker) or (None, None)
        why = repo.dead_reason(host, pid, job.heartbeat_at, stale_after_s, now)
        if why:
            out.append((job, f"worker {job.worker}: {why}"))
    return out


def requeue_stale(store: Store, stale_after_s: float = JOB_STALE_AFTER_S) -> list[int]:
    """Jobs whose worker is dead go back to the queue (or fail, out of attempts).

    The runs the dead worker had open are marked stale first, so that the job's next attempt
    resumes them (``resume="auto"``) instead of starting a second run of their config.
    """
    handed = []
    for job, why in dead_jobs(store, stale_after_s):
        proc = repo.parse_process(job.worker)
        if proc is not None:
            repo.mark_process_runs_stale(store, *proc, f"{why}; its job {job.id} was handed back")
        status = "queued" if job.attempts < job.max_attempts else "failed"
        with store.session() as s:
            got = s.execute(update(Job).where(Job.id == job.id, Job.status == "running", Job.worker == job.worker)
                            .values(status=status, worker=None, finished_at=utcnow() if status == "failed" else None,
                                    error=f"{why} (attempt {job.attempts} of {job.max_attempts})"))
        if got.rowcount == 1:
            handed.append(job.id)
    return handed


def adopt(store: Store, job_id: int, worker: str) -> Job | None:
    """Make ``worker`` the holder of a running job (a Ray task taking over the job the driver claimed,
    or a retry of a task whose node died); a previous holder's open runs are marked stale so that
    this attempt resumes them. The job, or None when it is no longer running."""
    with store.session() as s:
        job = s.get(Job, job_id)
        if job is None or job.status != "running":
            return None
        prev = job.worker
    proc = repo.parse_process(prev)
    if proc is not None and prev != worker:
        repo.mark_process_runs_stale(store, *proc, f"its job {job_id} was taken over by {worker}")
    with store.session() as s:
        s.execute(update(Job).where(Job.id == job_id, Job.status == "running").values(
            worker=worker, heartbeat_at=utcnow()))
        return s.get(Job, job_id)


def _ready_query():
    dep = aliased(Job)
    not_done = exists().where(JobDep.job_id == Job.id, JobDep.depends_on == dep.id, dep.status != "done")
    return select(Job.id).where(Job.status == "queued", ~not_done).order_by(Job.id)


def claim(store: Store, worker: str, stale_after_s: float = JOB_STALE_AFTER_S,
          stages: Iterable[str] | None = None) -> Job | None:
    """Atomically take the oldest ready job: at most one worker gets each."""
    requeue_stale(store, stale_after_s)
    q = _ready_query()
    if stages is not None:
        q = q.where(Job.stage.in_(list(stages)))
    with store.session() as s:
        candidates = list(s.scalars(q.limit(20)))
    for jid in candidates:
        job = _take(store, jid, worker)
        if job is not None:
            return job
    return None


def _take(store: Store, job_id: int, worker: str, want: Callable[[Job], bool] | None = None) -> Job | None:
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


def _held(job_id: int, worker: str | None):
    """The job's row while ``worker`` (if given) still holds it: a worker whose job was handed back
    records nothing more for it."""
    q = (Job.id == job_id,)
    return q if worker is None else (*q, Job.status == "running", Job.worker == worker)


def job_heartbeat(store: Store, job_id: int, worker: str | None = None) -> None:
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
    with store.session() as s:
        job = s.get(Job, job_id)
        if job is not None and job.status == "running" and (worker is None or job.worker == worker):
            job.status, job.worker, job.error, job.attempts = "queued", None, why, max(job.attempts - 1, 0)
