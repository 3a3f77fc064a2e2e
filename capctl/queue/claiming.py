"""Who holds which job: atomic claims, heartbeats, outcomes, and jobs of dead workers handed back.

The rules live here; every read and write of the job table is :mod:`capctl.store.jobs` (a claim is
its atomic :func:`~capctl.store.jobs.take`).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable

from capctl.errors import UserError
from capctl.store import jobs, repo
from capctl.store.db import Store, utcnow
from capctl.store.jobs import fail, finish, hand_back
from capctl.store.jobs import heartbeat as job_heartbeat
from capctl.store.models import Job

__all__ = ["JOB_STALE_AFTER_S", "HEARTBEAT_S", "STALE_HEARTBEATS", "SHORT_FIRST", "check_timing", "dead_jobs",
           "RUN_KIND", "attempt_note", "progress_of", "requeue_stale", "adopt", "next_ready", "claim",
           "job_heartbeat", "finish", "fail", "hand_back"]

JOB_STALE_AFTER_S = 120.0
HEARTBEAT_S = 10.0
#: ``stale_after_s`` must span this many heartbeats: a live job must never look dead between two
STALE_HEARTBEATS = 3
#: Stages claimed before the others when ready: minutes where an expert or a learner takes hours.
#: Each finished one makes its dependents ready sooner, and rollouts first means that the learners
#: they feed become ready together, so that a worker with ``--lockstep N`` trains them as one group
#: instead of taking the first one alone (the oldest-first order took a learner as soon as its own
#: rollout was done, before the next experiment's rollout had run).
SHORT_FIRST = ("rollout", "evaluate")
#: the kind of run each stage's job makes
RUN_KIND = {"expert": "expert", "rollout": "rollout", "imitate": "learner", "evaluate": "evaluation"}


def check_timing(stale_after_s: float, heartbeat_s: float = HEARTBEAT_S, *,
                 names: tuple[str, str] = ("a stale-after of", "the heartbeat interval")) -> None:
    """Refuse a heartbeat / hand-back pair under which a live job would look dead (and run twice).
    ``names``: how the message calls the stale-after and the heartbeat (the CLI passes its options')."""
    stale, beat = names
    if not (math.isfinite(heartbeat_s) and heartbeat_s > 0):
        raise UserError(f"{beat} must be a finite number of seconds > 0, got {heartbeat_s:g}")
    if not math.isfinite(stale_after_s) or stale_after_s < STALE_HEARTBEATS * heartbeat_s:
        raise UserError(f"{stale} {stale_after_s:g} s is too short: a job heartbeats every {heartbeat_s:g} s "
                        f"({beat}), so a running job would look dead between heartbeats and run twice; use at "
                        f"least {STALE_HEARTBEATS * heartbeat_s:g} s ({STALE_HEARTBEATS} heartbeats)")


def dead_jobs(store: Store, stale_after_s: float = JOB_STALE_AFTER_S) -> list[tuple[Job, str]]:
    """Running jobs whose worker is dead (:func:`capctl.store.repo.dead_reason`), with why."""
    now = utcnow()
    out = []
    for job in jobs.running_jobs(store):
        host, pid = repo.parse_process(job.worker) or (None, None)
        why = repo.dead_reason(host, pid, job.heartbeat_at, stale_after_s, now)
        if why:
            out.append((job, f"worker {job.worker}: {why}"))
    return out


def progress_of(store: Store, job: Job) -> tuple[int, int] | None:
    """(run id, step) of the newest checkpoint that ``job``'s run saved since the job was claimed,
    while its worker held it: the attempt made progress that the next one resumes from. None when
    it saved none (or the job trains nothing: a rollout, an evaluation)."""
    proc = repo.parse_process(job.worker)
    kind = RUN_KIND.get(job.stage)
    if proc is None or kind not in ("expert", "learner") or job.claimed_at is None:
        return None
    seed = job.spec.get("seed")
    got = repo.checkpoints_since(store, *proc, kind, job.experiment, job.claimed_at,
                                 seed=int(seed) if seed is not None else None)
    return got[0] if got else None


def attempt_note(job: Job, progress: tuple[int, int] | None) -> str:
    """What a dead worker's attempt comes to, given :func:`progress_of`: not counted, or counted."""
    if progress is not None:
        return (f"attempt {job.attempts} of {job.max_attempts} not counted: run {progress[0]} saved a checkpoint "
                f"at step {progress[1]:,} before it stopped")
    return f"attempt {job.attempts} of {job.max_attempts}"


def requeue_stale(store: Store, stale_after_s: float = JOB_STALE_AFTER_S) -> list[int]:
    """Jobs whose worker is dead go back to the queue (or fail, out of attempts).

    An attempt that saved a checkpoint before its worker died is not counted: the next attempt
    resumes from that checkpoint, so a job cut off again and again (a session's end, a batch
    system's preemption, a machine taken back) goes on while each attempt gets further, and only
    one that dies before its first checkpoint, again and again, runs out of attempts.

    The runs the dead worker had open are marked stale first, so that the job's next attempt
    resumes them (``resume="auto"``) instead of starting a second run of their config.
    """
    dead = [(job, why, progress_of(store, job)) for job, why in dead_jobs(store, stale_after_s)]
    handed = []  # progress first, for every job: marking a worker's runs stale releases them (no pid)
    for job, why, got in dead:
        proc = repo.parse_process(job.worker)
        if proc is not None:
            repo.mark_process_runs_stale(store, *proc, f"{why}; its job {job.id} was handed back")
        status = "queued" if got is not None or job.attempts < job.max_attempts else "failed"
        if jobs.requeue(store, job.id, job.worker, status, f"{why} ({attempt_note(job, got)})", counted=got is None):
            handed.append(job.id)
    return handed


def adopt(store: Store, job_id: int, worker: str) -> Job | None:
    """Make ``worker`` the holder of a running job (a Ray task taking over the job the driver claimed,
    or a retry of a task whose node died); a previous holder's open runs are marked stale so that
    this attempt resumes them. The job, or None when it is no longer running."""
    job = jobs.get_job(store, job_id)
    if job is None or job.status != "running":
        return None
    prev = job.worker
    proc = repo.parse_process(prev)
    if proc is not None and prev != worker:
        repo.mark_process_runs_stale(store, *proc, f"worker {prev}: its job {job_id} was taken over by {worker}")
    return jobs.set_worker(store, job_id, worker)


def next_ready(store: Store, limit: int = 5) -> list[int]:
    """The ready queued jobs in the order a free worker takes them (:func:`claim`'s order: the short
    stages first, then the oldest)."""
    return jobs.ready_ids(store, None, limit=limit, first=SHORT_FIRST)


def claim(store: Store, worker: str, stale_after_s: float = JOB_STALE_AFTER_S,
          stages: Iterable[str] | None = None, exclude: Collection[int] = ()) -> Job | None:
    """Atomically take a ready job, at most one worker each: the oldest of the short stages
    (:data:`SHORT_FIRST`) if one is ready, else the oldest ready job; none of ``exclude`` (the jobs
    a worker left for now)."""
    requeue_stale(store, stale_after_s)
    ready = jobs.ready_ids(store, stages, limit=20 + len(exclude), first=SHORT_FIRST)
    for jid in (j for j in ready if j not in exclude):
        job = jobs.take(store, jid, worker)
        if job is not None:
            return job
    return None
