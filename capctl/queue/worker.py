"""A worker: claim ready jobs, run each through the pipeline (alone or a lockstep group) with
heartbeats, record its outcome."""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable, Container, Sequence

from capctl.config import Matrix
from capctl.errors import TrainingElsewhere
from capctl.queue.claiming import JOB_STALE_AFTER_S, check_timing, claim, fail, finish, hand_back, job_heartbeat
from capctl.queue.runjobs import job_expert_trainer, job_learner_trainer
from capctl.queue.status import drained, queued_ids
from capctl.runs import LOCKSTEP_GENERATOR
from capctl.store import jobs as _jobs
from capctl.store import repo
from capctl.store.db import Store
from capctl.store.models import Job

#: seconds a worker leaves a job whose config is training in another process before it tries again
DEFER_S = 60.0


def _dep_run(store: Store, job: Job) -> int:
    runs = _jobs.dependency_run_ids(store, job.id)
    if len(runs) != 1 or runs[0] is None:
        raise RuntimeError(f"job {job.id} needs exactly one finished dependency, found {runs}")
    return runs[0]


def run_job(store: Store, matrix: Matrix, job: Job) -> int | None:
    """Execute one job through the pipeline; the run id it produced."""
    from capctl import pipeline

    sp = job.spec
    if job.stage == "expert":
        return pipeline.train_expert(store, matrix, exp=sp["exp"], algo=sp["algo"], reward=sp["reward"],
                                     seed=sp["seed"], profile=sp["profile"], timesteps=sp.get("timesteps"),
                                     resume="auto", trainer=job_expert_trainer(matrix, sp)).run_id
    if job.stage == "rollout":
        return pipeline.rollout(store, matrix, exp=sp["exp"], run_id=_dep_run(store, job), seed=sp["seed"])[0]
    if job.stage == "imitate":
        return pipeline.imitate(store, matrix, exp=sp["exp"], method=sp["method"], learner=sp["learner"],
                                expert_buffer=sp["expert_buffer"], seed=sp["seed"], profile=sp["profile"],
                                timesteps=sp.get("timesteps"), rollout_run=_dep_run(store, job), resume="auto",
                                trainer=job_learner_trainer(sp)).run_id
    if job.stage == "evaluate":
        if sp.get("controller"):
            return pipeline.evaluate(store, matrix, exp=sp["exp"], controller=sp["controller"],
                                     profile=sp["profile"], horizon_s=sp.get("horizon_s")).run_id
        run = sp["run"] if "run" in sp else _dep_run(store, job)  # a named run (queue --missing) or the dependency's
        return pipeline.evaluate(store, matrix, run_id=run, profile=sp["profile"]).run_id
    raise RuntimeError(f"unknown stage {job.stage!r}")


class _Beat(threading.Thread):
    def __init__(self, store: Store, job_id: int, every_s: float, worker: str | None = None) -> None:
        super().__init__(daemon=True)
        self.store, self.job_id, self.every_s, self.worker = store, job_id, every_s, worker
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.every_s):
            try:
                job_heartbeat(self.store, self.job_id, self.worker)
            except Exception:  # a missed beat is not fatal; the next one may land
                pass


def _lockstep_key(job: Job) -> tuple | None:
    """Jobs with the same key train together in lockstep: SAC expert jobs of the same algorithm preset,
    reward, profile and budget override (the same network shapes and update rule), and GAIL-SAC
    learner jobs of the same profile, budget override and lockstep trainer (``lockstep``: fused Adam,
    ``lockstep-sb3adam``: SB3's; their generators' preset is their experts', the profile's SAC; any
    expert buffer: the discriminators stay separate). Only jobs queued with a lockstep trainer: any
    other job trains alone, as its trainer says."""
    sp = job.spec
    if job.stage == "imitate" and sp.get("method") == "gail" and sp.get("learner") == "sac" and \
            sp.get("trainer") in LOCKSTEP_GENERATOR:
        return ("imitate", sp["profile"], sp.get("timesteps"), sp["trainer"])
    if sp.get("trainer") != "lockstep" or job.stage != "expert" or sp.get("algo") != "sac":
        return None
    return (sp["algo"], sp.get("reward"), sp["profile"], sp.get("timesteps"))


def lockstep_limit(job: Job, lockstep: int, learner_lockstep: int | None = None) -> int:
    """How many jobs a worker trains together with ``job``, the one it claimed first: ``lockstep``,
    or for a learner job ``learner_lockstep`` where given (``capctl run --learner-lockstep``: experts
    three to a process fit a working session, a group of learners may not, docs/lockstep.md)."""
    return learner_lockstep if job.stage == "imitate" and learner_lockstep is not None else lockstep


def claim_lockstep(store: Store, worker: str, first: Job, limit: int, exclude: Container[int] = ()) -> list[Job]:
    """``first`` plus up to ``limit - 1`` more ready jobs of its stage that can train in lockstep with it
    (none of ``exclude``)."""
    key = _lockstep_key(first)
    group = [first]
    if key is None:
        return group
    for jid in _jobs.ready_ids(store, [first.stage], limit=200):
        if len(group) >= limit:
            break
        if jid in exclude:
            continue
        job = _jobs.take(store, jid, worker, want=lambda j: _lockstep_key(j) == key)
        if job is not None:
            group.append(job)
    return group


def _recorded(store: Store, jobs: Sequence[Job], heartbeat_s: float,
              work: Callable[[], Sequence[int | None]]) -> list[tuple[str, str]]:
    """Run ``work`` (the run id of each job) with the jobs' heartbeats and record each job's outcome:
    (new status, run or error text); an exception fails every job of the call, and any run this
    process left running (one that failed while being set up) is marked failed with the error.
    Ctrl-C or SIGTERM hands the jobs back at once (their runs are marked interrupted) and re-raises.
    A config already training in another live process (:class:`~capctl.errors.TrainingElsewhere`)
    hands the jobs back too, their attempts not counted: ``("deferred", why)`` each (the worker
    leaves them for a while; the run they wait for is the one they would make)."""
    beats = [_Beat(store, j.id, heartbeat_s, j.worker) for j in jobs]
    for b in beats:
        b.start()
    try:
        run_ids = work()
    except KeyboardInterrupt:
        repo.end_own_runs(store, "interrupted", "interrupted (Ctrl-C or SIGTERM)")
        _hand_back_stopped(store, jobs)
        raise
    except TrainingElsewhere as exc:  # a lockstep partner's run this call opened resumes with its job
        repo.end_own_runs(store, "interrupted", f"its lockstep group waits for run {exc.run_id}")
        for j in jobs:
            hand_back(store, j.id, j.worker, f"waiting: {exc}")
        return [("deferred", str(exc)) for _ in jobs]
    except Exception as exc:
        err = "".join(traceback.format_exception_only(exc)).strip()
        repo.end_own_runs(store, "failed", err)
        return [(fail(store, j.id, err, j.worker), str(exc)) for j in jobs]
    finally:
        for b in beats:
            b.stop.set()
    for j, run_id in zip(jobs, run_ids):
        finish(store, j.id, run_id, j.worker)
    return [("done", f"run {run_id}") for run_id in run_ids]


def _hand_back_stopped(store: Store, jobs: Sequence[Job], when: str = "") -> None:
    """The jobs of a worker stopped by Ctrl-C or SIGTERM (``when``: at which point), back to the
    queue at once, their attempts not counted."""
    for j in jobs:
        hand_back(store, j.id, j.worker, f"worker {j.worker} was stopped (SIGTERM or Ctrl-C){when}; handed back")


def execute_lockstep(store: Store, matrix: Matrix, group: Sequence[Job], heartbeat_s: float = 10.0
                     ) -> list[tuple[str, str]]:
    """Run claimed expert (or GAIL-SAC learner) jobs together in lockstep; each job's outcome as
    :func:`execute` gives it."""
    from capctl import pipeline

    if len(group) == 1:
        return [execute(store, matrix, group[0], heartbeat_s)]
    sp = group[0].spec
    if group[0].stage == "imitate":
        def learners() -> list[int]:
            outs = pipeline.imitate_lockstep(
                store, matrix, learners=[{"exp": j.spec["exp"], "seed": j.spec["seed"],
                                          "expert_buffer": j.spec["expert_buffer"],
                                          "rollout_run": _dep_run(store, j)} for j in group],
                profile=sp["profile"], timesteps=sp.get("timesteps"), resume="auto", trainer=sp["trainer"])
            return [o.run_id for o in outs]

        return _recorded(store, group, heartbeat_s, learners)

    def work() -> list[int]:
        outs = pipeline.train_experts_lockstep(
            store, matrix, pairs=[(j.spec["exp"], j.spec["seed"]) for j in group], algo=sp["algo"],
            reward=sp["reward"], profile=sp["profile"], timesteps=sp.get("timesteps"), resume="auto")
        return [o.run_id for o in outs]

    return _recorded(store, group, heartbeat_s, work)


def work(store: Store, matrix: Matrix, *, worker: str | None = None, stale_after_s: float = JOB_STALE_AFTER_S,
         heartbeat_s: float = 10.0, poll_s: float = 1.0, until_idle: bool = True,
         on_event: Callable[[str, Job, str], None] | None = None, lockstep: int = 1,
         defer_s: float = DEFER_S, learner_lockstep: int | None = None) -> int:
    """A worker: claim and run ready jobs until none is left (and none is running); jobs done.

    ``lockstep > 1``: a claimed SAC expert job (or GAIL-SAC learner job) takes up to ``lockstep - 1``
    more ready compatible jobs of its stage with it, and they train together in one process
    (:func:`execute_lockstep`); ``learner_lockstep``, where given, is that N for learner jobs
    (:func:`lockstep_limit`). A job whose config is training in another live process (say a
    ``capctl imitate`` beside the queue) is handed back uncounted and left for ``defer_s`` while
    the worker takes other jobs (event ``"wait"``); once that run has finished, the job finds it
    trained and is done with it.
    """
    check_timing(stale_after_s, heartbeat_s)
    import torch

    torch.set_num_threads(1)
    worker = worker or repo.process_name()
    from capctl.pipeline import sigterm_as_interrupt

    with sigterm_as_interrupt():  # SIGTERM unwinds the worker like Ctrl-C: its job is handed back at once
        return _work_loop(store, matrix, worker, stale_after_s, heartbeat_s, poll_s, until_idle, on_event, lockstep,
                          defer_s, learner_lockstep)


def _work_loop(store: Store, matrix: Matrix, worker: str, stale_after_s: float, heartbeat_s: float, poll_s: float,
               until_idle: bool, on_event, lockstep: int, defer_s: float, learner_lockstep: int | None) -> int:
    n = 0
    deferred: dict[int, float] = {}  # job id: the time.monotonic() before which this worker leaves it
    while True:
        now = time.monotonic()
        for jid in [jid for jid, until in deferred.items() if until <= now]:
            del deferred[jid]
        job = claim(store, worker, stale_after_s, exclude=deferred)
        if job is None:
            if not until_idle:
                time.sleep(poll_s)
                continue
            if drained(store) and not set(deferred) & set(queued_ids(store)):  # nor a job left waiting
                return n
            time.sleep(poll_s)  # dependencies still running in other workers, or a job waiting
            continue
        group = [job]
        try:  # Ctrl-C or SIGTERM between the claim and the job's start hands the claimed jobs back too
            limit = lockstep_limit(job, lockstep, learner_lockstep)
            group = claim_lockstep(store, worker, job, limit, exclude=deferred) if limit > 1 else [job]
            for j in group:
                if on_event:
                    on_event("start", j, "" if len(group) == 1 else f"lockstep x{len(group)}")
        except KeyboardInterrupt:
            _hand_back_stopped(store, group, " before the job started")
            raise
        results = execute_lockstep(store, matrix, group, heartbeat_s)
        for j, (status, detail) in zip(group, results):
            n += status == "done"
            if status == "deferred":
                deferred[j.id] = time.monotonic() + defer_s
            if on_event:
                on_event({"queued": "retry", "deferred": "wait"}.get(status, status), j, detail)


def execute(store: Store, matrix: Matrix, job: Job, heartbeat_s: float = 10.0) -> tuple[str, str]:
    """Run a claimed job with heartbeats and record the outcome: (new status, run or error text)."""
    return _recorded(store, [job], heartbeat_s, lambda: [run_job(store, matrix, job)])[0]
