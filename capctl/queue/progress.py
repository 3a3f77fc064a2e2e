"""What ``capctl run``'s live display shows: the queue's jobs per status and each running job's
run, its steps, rate and ETA, read from the database."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from capctl.queue.status import status_counts
from capctl.store import jobs, repo
from capctl.store.db import Store
from capctl.store.models import Job

#: the kind of run each stage's job makes
RUN_KIND = {"expert": "expert", "rollout": "rollout", "imitate": "learner", "evaluate": "evaluation"}


@dataclass(frozen=True)
class JobProgress:
    """A running job and its run's progress, from the database (steps: the run's last heartbeat)."""

    job_id: int
    label: str
    worker: str | None
    run_id: int | None = None
    steps: int | None = None
    total: int | None = None
    steps_per_s: float | None = None
    eta_s: float | None = None


@dataclass(frozen=True)
class QueueProgress:
    counts: dict[str, int]  # by status, every stage together
    running: list[JobProgress]

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class ProgressMeter:
    """What ``capctl run``'s live display shows, read from the database: the jobs per status and, for
    each running job, the run its worker has open (same worker ``host:pid``, kind, experiment and seed),
    its steps and total, its rate and ETA. The rate is measured between the first heartbeat this
    meter saw of the run and its newest (so a resumed run's earlier steps do not count); until a
    second heartbeat, it is the run's rate since its newest checkpoints (:func:`checkpoint_rate`),
    and before it has one, its average since it started."""

    def __init__(self) -> None:
        self._first: dict[int, tuple[Any, int]] = {}

    def sample(self, store: Store) -> QueueProgress:
        counts: dict[str, int] = {}
        for c in status_counts(store).values():
            for k, v in c.items():
                counts[k] = counts.get(k, 0) + v
        running = jobs.running_jobs(store)
        runs = repo.list_runs(store, status="running")[::-1]  # the newest first
        out = []
        for j in running:
            run = next((r for r in runs if f"{r.host}:{r.pid}" == j.worker and r.kind == RUN_KIND.get(j.stage)
                        and r.exp_key == j.experiment and j.spec.get("seed", r.seed) == r.seed), None)
            out.append(self._progress(store, j, run))
        return QueueProgress(counts, out)

    def _progress(self, store: Store, job: Job, run) -> JobProgress:
        if run is None:
            return JobProgress(job.id, job.label, job.worker)
        steps, total, beat = run.timesteps_done or 0, run.total_timesteps, run.heartbeat_at
        first = self._first.setdefault(run.id, (beat, steps))
        rate = None
        if beat is not None and first[0] is not None and beat > first[0] and steps > first[1]:
            rate = (steps - first[1]) / (beat - first[0]).total_seconds()
        else:
            rate = checkpoint_rate(store, run.id, steps, beat, job.claimed_at)
        if rate is None and beat is not None and beat > run.started_at and steps:
            rate = steps / (beat - run.started_at).total_seconds()
        eta = (total - steps) / rate if rate and total and total >= steps else None
        return JobProgress(job.id, job.label, job.worker, run.id, steps, total, rate, eta)


def checkpoint_rate(store: Store, run_id: int, steps: int | None = None, beat=None, since=None) -> float | None:
    """A run's steps/s now, from its checkpoints to its last heartbeat (``steps`` done at ``beat``):
    over the window from its second-newest checkpoint, so that it spans one whole checkpoint cycle
    (validation and saving included). ``since``: when its job was claimed; a resumed run starts
    again from its newest checkpoint then, so the window never reaches back across the stop: it
    begins at the second-newest checkpoint made since, else at the newest one made since, else at
    ``since`` itself from the newest checkpoint's step. None while the window is under 30 s."""
    if beat is None or steps is None:
        return None
    cks = sorted((a for a in repo.artifacts_of(store, run_id, "checkpoint") if a.step is not None),
                 key=lambda a: a.step)
    after = [a for a in cks if since is None or a.created_at >= since]
    if after:
        start = after[-2] if len(after) >= 2 else after[-1]
        start_step, start_at = start.step, start.created_at
    elif cks:
        start_step, start_at = cks[-1].step, since
    else:
        return None
    dt = (beat - start_at).total_seconds()
    return (steps - start_step) / dt if dt >= 30 and steps > start_step else None
