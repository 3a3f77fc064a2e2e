"""The queue's state: counts per stage and status, blocked jobs and why, whether it is drained
(read through :mod:`capctl.store.jobs`)."""

from __future__ import annotations

from capctl.queue.expand import STAGES
from capctl.store import jobs as _jobs
from capctl.store.db import Store
from capctl.store.jobs import queued_ids
from capctl.store.models import Job

__all__ = ["drained", "any_ready_later", "queued_ids", "status_counts", "blocked", "jobs"]


def drained(store: Store) -> bool:
    """Nothing is running that could still make a queued job ready: the queue is done (or blocked)."""
    busy = sum(c.get("running", 0) for c in status_counts(store).values())
    return busy == 0 or not any_ready_later(store)


def any_ready_later(store: Store) -> bool:
    """Whether a queued job could still become ready (none of its dependencies failed)."""
    return bool(set(queued_ids(store)) - set(blocked(store)))


def status_counts(store: Store) -> dict[str, dict[str, int]]:
    """{stage: {status: count}}, every stage named (those without jobs empty)."""
    out: dict[str, dict[str, int]] = {st: {} for st in STAGES}
    for stage, counts in _jobs.status_counts(store).items():
        out.setdefault(stage, {}).update(counts)
    return out


def blocked(store: Store) -> dict[int, str]:
    """Queued jobs that cannot start because a dependency failed: {job id: why}."""
    out: dict[int, str] = {}
    for jid, did, dlabel, derr in _jobs.failed_dependencies(store):
        out[jid] = f"waits for job {did} ({dlabel}), which failed: {derr}"
    # transitively: a job waiting on a blocked job is blocked too
    edges = _jobs.queued_dependencies(store)
    changed = True
    while changed:
        changed = False
        for jid, did in edges:
            if did in out and jid not in out:
                out[jid] = f"waits for job {did}, which is blocked"
                changed = True
    return out


def jobs(store: Store) -> list[Job]:
    """Every job, by id."""
    return _jobs.all_jobs(store)
