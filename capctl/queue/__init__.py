"""The job queue: the experiment matrix expanded into dependent jobs in the results database.

A job is one pipeline call (train an expert, roll it out, train a learner, evaluate a run) with its
arguments. Jobs depend on jobs: a rollout on its expert, a learner on its rollout, an evaluation on
what it evaluates. Workers claim ready jobs atomically (``UPDATE ... WHERE status = 'queued'``,
one row or none, on SQLite and PostgreSQL alike: :func:`capctl.store.jobs.take`, where all the
queue's SQL is), heartbeat while they run, and record the run id
or the error. A job whose worker died (:func:`capctl.store.repo.dead_reason`: no heartbeat for
``stale_after_s``, or its process gone on this host) goes back to the queue with the runs its worker
had open marked stale, so that its next attempt resumes them from their newest valid checkpoint; a
failing job is retried up to ``max_attempts`` times; its dependents wait, and ``blocked()`` says why.

One module a part, each importing only those before it: :mod:`~capctl.queue.runjobs` (the job
of one run: its key, its trainer, the run already stored that it makes), :mod:`~capctl.queue.expand`
(the matrix as jobs), :mod:`~capctl.queue.claiming` (who holds which job), :mod:`~capctl.queue.status` (counts,
blocked jobs), :mod:`~capctl.queue.worker` (running jobs through the pipeline),
:mod:`~capctl.queue.pool` (local worker processes), :mod:`~capctl.queue.progress` (what ``capctl run``
shows while it runs, and the training the queue has left). ``capctl.queue.X`` re-exports their names as
the CLI, the Ray backend and the tests call them.
"""

from capctl.queue.claiming import (
    HEARTBEAT_S,
    JOB_STALE_AFTER_S,
    STALE_HEARTBEATS,
    adopt,
    attempt_note,
    check_timing,
    claim,
    dead_jobs,
    fail,
    finish,
    hand_back,
    job_heartbeat,
    next_ready,
    progress_of,
    requeue_stale,
)
from capctl.queue.expand import (
    ABLATIONS,
    JOB_DDPG_TRAINER,
    JOB_LEARNER_TRAINER,
    LEARNER_TRAINERS,
    STAGES,
    TRAINERS,
    Expansion,
    add_job,
    dequeue,
    expand,
    job_expert_trainer,
    job_learner_trainer,
    parse_experiments,
    queue_missing,
)
from capctl.queue.pool import reap_workers, start_workers, wait_workers
from capctl.queue.progress import (
    RUN_KIND,
    TRAINING,
    JobProgress,
    ProgressMeter,
    QueueProgress,
    WorkLeft,
    job_budget,
    work_left,
)
from capctl.queue.status import any_ready_later, blocked, drained, jobs, queued_ids, status_counts
from capctl.queue.worker import DEFER_S, claim_lockstep, execute, execute_lockstep, lockstep_limit, run_job, work
from capctl.queue.worker import _lockstep_key as _lockstep_key

__all__ = [
    "ABLATIONS", "DEFER_S", "Expansion", "HEARTBEAT_S", "JOB_DDPG_TRAINER", "JOB_LEARNER_TRAINER",
    "JOB_STALE_AFTER_S", "JobProgress", "LEARNER_TRAINERS", "ProgressMeter", "QueueProgress", "RUN_KIND", "STAGES",
    "STALE_HEARTBEATS", "TRAINERS", "TRAINING", "WorkLeft", "add_job", "adopt", "any_ready_later", "attempt_note",
    "blocked", "check_timing", "claim", "claim_lockstep", "dead_jobs", "dequeue", "drained", "execute",
    "execute_lockstep", "expand", "fail", "finish", "hand_back", "job_budget", "job_heartbeat", "job_expert_trainer",
    "job_learner_trainer", "jobs", "lockstep_limit", "next_ready", "parse_experiments", "progress_of",
    "queue_missing", "queued_ids", "reap_workers", "requeue_stale", "run_job", "start_workers", "status_counts",
    "wait_workers", "work", "work_left",
]
