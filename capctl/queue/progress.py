"""What ``capctl run``'s live display and ``capctl status`` show: the queue's jobs per status, each
running job's run, its steps, rate and ETA, and the training the queue has left, read from the
database."""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from capctl.config import Matrix
from capctl.errors import CapctlError
from capctl.queue.claiming import RUN_KIND
from capctl.queue.status import status_counts
from capctl.store import jobs, repo
from capctl.store.db import Store
from capctl.store.models import Job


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


#: the stages whose jobs train for a budget of steps (an expert, a GAIL learner); the others take minutes
TRAINING = ("expert", "imitate")


@dataclass(frozen=True)
class WorkLeft:
    """What the queue has still to do (:func:`work_left`): the jobs not done per stage, the steps the
    training stages have left, and how fast the running jobs train now."""

    jobs: dict[str, int]  # stage -> queued (not blocked) and running jobs
    steps: dict[str, int]  # a training stage -> the steps its jobs have left
    #: the running jobs' steps/s together, now (None: none is measured yet), and how many those are
    rate: float | None = None
    measured: int = 0
    #: jobs whose budget the matrix no longer resolves (an experiment or profile gone from it)
    unknown: list[int] = field(default_factory=list)

    @property
    def eta_s(self) -> float | None:
        """The training left at :attr:`rate`: how long it takes if the mix of work stays as it runs now."""
        total = sum(self.steps.values())
        return total / self.rate if self.rate and total else None


def job_budget(matrix: Matrix, job: Job) -> int:
    """The steps a training job's run trains (its own ``timesteps``, else the matrix's budget for its
    experiment and profile, as :func:`capctl.pipeline.expert_config` and
    :func:`capctl.pipeline.learner_config` resolve it); 0 for a BC learner, which takes no steps."""
    sp = job.spec
    if job.stage == "imitate" and sp.get("method", "gail") != "gail":
        return 0
    if sp.get("timesteps") is not None:
        return int(sp["timesteps"])
    if "profile" not in sp:
        raise CapctlError(f"job {job.id} names no profile")
    return matrix.budget(sp["exp"], sp["profile"])


def work_left(matrix: Matrix, every: Iterable[Job], running: Sequence[JobProgress] = (),
              stuck: Collection[int] = ()) -> WorkLeft:
    """Of the queue's jobs (``every``, :func:`capctl.queue.status.jobs`), those not done (a blocked one,
    of ``stuck``, :func:`capctl.queue.status.blocked`: it waits for a failed job, so it is not work
    left) and the steps their trainings have left: a running job's from its run's steps
    (``running``, as :meth:`ProgressMeter.sample` reads them), a queued one's its whole budget (one
    that will resume an interrupted run has less); the rate is the running jobs' together."""
    prog = {p.job_id: p for p in running}
    n: dict[str, int] = {}
    steps: dict[str, int] = {st: 0 for st in TRAINING}
    unknown = []
    for j in every:
        if j.status not in ("queued", "running") or j.id in stuck:
            continue
        n[j.stage] = n.get(j.stage, 0) + 1
        if j.stage not in TRAINING:
            continue
        p = prog.get(j.id)
        if p is not None and p.total is not None and p.steps is not None:
            steps[j.stage] += max(0, p.total - p.steps)
            continue
        try:
            steps[j.stage] += job_budget(matrix, j)
        except CapctlError:
            unknown.append(j.id)
    rates = [p.steps_per_s for p in running if p.steps_per_s]
    return WorkLeft(n, steps, sum(rates) if rates else None, len(rates), unknown)
