"""The queue's state: counts per stage and status, blocked jobs and why, whether it is drained."""

from __future__ import annotations

from sqlalchemy import and_, func, select
from sqlalchemy.orm import aliased

from capctl.queue.expand import STAGES
from capctl.store.db import Store
from capctl.store.models import Job, JobDep


def drained(store: Store) -> bool:
    """Nothing is running that could still make a queued job ready: the queue is done (or blocked)."""
    busy = sum(c.get("running", 0) for c in status_counts(store).values())
    return busy == 0 or not any_ready_later(store)


def any_ready_later(store: Store) -> bool:
    """Whether a queued job could still become ready (none of its dependencies failed)."""
    return bool(set(queued_ids(store)) - set(blocked(store)))


def queued_ids(store: Store) -> list[int]:
    with store.session() as s:
        return list(s.scalars(select(Job.id).where(Job.status == "queued")))


def status_counts(store: Store) -> dict[str, dict[str, int]]:
    """{stage: {status: count}}."""
    out: dict[str, dict[str, int]] = {st: {} for st in STAGES}
    with store.session() as s:
        for stage, status, n in s.execute(select(Job.stage, Job.status, func.count()).group_by(Job.stage, Job.status)):
            out.setdefault(stage, {})[status] = int(n)
    return out


def blocked(store: Store) -> dict[int, str]:
    """Queued jobs that cannot start because a dependency failed: {job id: why}."""
    dep = aliased(Job)
    with store.session() as s:
        rows = s.execute(select(Job.id, dep.id, dep.label, dep.error).join(JobDep, JobDep.job_id == Job.id)
                         .join(dep, and_(dep.id == JobDep.depends_on, dep.status == "failed"))
                         .where(Job.status == "queued"))
        out: dict[int, str] = {}
        for jid, did, dlabel, derr in rows:
            out[jid] = f"waits for job {did} ({dlabel}), which failed: {derr}"
    # transitively: a job waiting on a blocked job is blocked too
    changed = True
    while changed:
        changed = False
        with store.session() as s:
            for jid, did in s.execute(select(JobDep.job_id, JobDep.depends_on).join(Job, Job.id == JobDep.job_id)
                                      .where(Job.status == "queued")):
                if did in out and jid not in out:
                    out[jid] = f"waits for job {did}, which is blocked"
                    changed = True
    return out


def jobs(store: Store) -> list[Job]:
    with store.session() as s:
        return list(s.scalars(select(Job).order_by(Job.id)))
