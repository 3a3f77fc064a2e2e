"""The job queue: the experiment matrix expanded into dependent jobs in the results database.

A job is one pipeline call (train an expert, roll it out, train a learner, evaluate a run) with its
arguments. Jobs depend on jobs: a rollout on its expert, a learner on its rollout, an evaluation on
what it evaluates. Workers claim ready jobs atomically (``UPDATE ... WHERE status = 'queued'``,
one row or none, on SQLite and PostgreSQL alike), heartbeat while they run, and record the run id
or the error. A job whose worker died (:func:`capctl.store.repo.dead_reason`: no heartbeat for
``stale_after_s``, or its process gone on this host) goes back to the queue with the runs its worker
had open marked stale, so that its next attempt resumes them from their newest valid checkpoint; a
failing job is retried up to ``max_attempts`` times; its dependents wait, and ``blocked()`` says why.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import and_, exists, func, select, update
from sqlalchemy.orm import aliased

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.paper import ABLATIONS as PAPER_ABLATIONS
from capctl.paper import LEARNER_EXPERIMENTS
from capctl.store import repo
from capctl.store.db import Store, utcnow
from capctl.store.models import Job, JobDep

__all__ = ["STAGES", "ABLATIONS", "expand", "add_job", "claim", "run_job", "work", "status_counts", "blocked",
           "parse_experiments", "JOB_STALE_AFTER_S", "HEARTBEAT_S", "execute", "drained", "check_timing",
           "dead_jobs", "adopt", "queue_missing"]

STAGES = ("expert", "rollout", "imitate", "evaluate")
TRAINERS = ("lean", "lockstep", "sb3")
ABLATIONS = ("algo", "reward", "learner", "expert-buffer")
JOB_STALE_AFTER_S = 120.0
HEARTBEAT_S = 10.0
#: ``stale_after_s`` must span this many heartbeats: a live job must never look dead between two
STALE_HEARTBEATS = 3


def check_timing(stale_after_s: float, heartbeat_s: float = HEARTBEAT_S) -> None:
    """Refuse a heartbeat / hand-back pair under which a live job would look dead (and run twice)."""
    if not (math.isfinite(heartbeat_s) and heartbeat_s > 0):
        raise UserError(f"the heartbeat interval must be a finite number of seconds > 0, got {heartbeat_s:g}")
    if not math.isfinite(stale_after_s) or stale_after_s < STALE_HEARTBEATS * heartbeat_s:
        raise UserError(f"--stale-after {stale_after_s:g} s is too short: a job heartbeats every {heartbeat_s:g} s, "
                        f"so a running job would look dead between heartbeats and run twice; use at least "
                        f"{STALE_HEARTBEATS * heartbeat_s:g} s ({STALE_HEARTBEATS} heartbeats)")


def _key(stage: str, spec: dict[str, Any], deps: Sequence[int]) -> str:
    blob = json.dumps({"stage": stage, "spec": spec, "deps": sorted(deps)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def add_job(store: Store, stage: str, experiment: str, label: str, spec: dict[str, Any],
            deps: Sequence[int] = (), max_attempts: int = 3, done_run: int | None = None) -> tuple[int, bool]:
    """Queue a job (or find the identical one); ``(id, created)``. ``done_run`` adds it as done."""
    key = _key(stage, spec, deps)
    with store.session() as s:
        old = s.scalar(select(Job.id).where(Job.key == key))
        if old is not None:
            return old, False
        now = utcnow()
        job = Job(key=key, stage=stage, experiment=experiment, label=label, spec=spec, max_attempts=max_attempts,
                  status="done" if done_run else "queued", run_id=done_run, created_at=now,
                  finished_at=now if done_run else None)
        s.add(job)
        s.flush()
        for d in deps:
            s.add(JobDep(job_id=job.id, depends_on=d))
        return job.id, True


def parse_experiments(matrix: Matrix, text: str) -> list[str]:
    """``all`` (every experiment and variant), ``1-14``, ``1,3,11:1e-2``: experiment keys of the matrix."""
    if text.strip() == "all":
        return [e.key for e in matrix.experiments]
    keys: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part and ":" not in part:
            lo, hi = part.split("-", 1)
            if not (lo.isdigit() and hi.isdigit()) or int(lo) > int(hi):
                raise UserError(f"bad experiment range {part!r} (e.g. 1-14)")
            keys += [matrix.experiment(i).key for i in range(int(lo), int(hi) + 1)]
        elif part:
            keys.append(matrix.experiment(part).key)
    return list(dict.fromkeys(keys))


@dataclass(frozen=True)
class Expansion:
    jobs: list[int]
    created: int


def expand(store: Store, matrix: Matrix, *, experiments: Sequence[str], stages: Sequence[str] = STAGES,
           ablations: Sequence[str] = (), seeds: Sequence[int] = (0,), profile: str = "quick",
           baseline: bool = True, max_attempts: int = 3, trainer: str | None = None) -> Expansion:
    """Queue the pipeline for these experiments (idempotent: queuing twice adds nothing).

    ``trainer`` fixes how the SAC experts and GAIL-SAC learners train (``lean``, ``lockstep``,
    ``sb3``; None: each one's default, :func:`capctl.pipeline.default_trainer`). It is part of the
    job, so the run a job makes never depends on the worker that claims it: only ``lockstep`` jobs
    train together under ``capctl run --lockstep N``, and one of them alone is a lockstep group of one.
    DDPG experts and GAIL-PPO learners have one trainer each and ignore it.
    """
    _check_trainer(trainer)

    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; known: {', '.join(STAGES)}")
    bad = [a for a in ablations if a not in ABLATIONS]
    if bad:
        raise UserError(f"unknown ablation(s) {', '.join(bad)}; known: {', '.join(ABLATIONS)}")
    matrix.profile(profile)
    add = _Adder(store, max_attempts)

    def evaluate(target: int, key: str, label: str) -> None:
        if "evaluate" in stages:
            _evaluate_job(add, key, label, profile, target)

    for key in experiments:
        e = matrix.experiment(key)
        if baseline and "evaluate" in stages:
            _pd_job(add, e.key, profile)
        for seed in seeds:
            variants = [("sac", None)]  # the paper's rules (capctl.paper) say which experiment gets which run
            if "algo" in ablations and e.key in PAPER_ABLATIONS["algo"].experiments:
                variants.append(("ddpg", None))
            if "reward" in ablations and e.key in PAPER_ABLATIONS["reward"].experiments:
                variants.append(("sac", "previous"))
            for algo, reward in variants:
                if not ({"expert", "rollout", "imitate"} & set(stages)) and "evaluate" not in stages:
                    continue
                ex, label = _expert_job(add, store, matrix, e.key, algo, reward, seed, profile, trainer)
                evaluate(ex, e.key, label)
                if algo != "sac" or reward is not None or e.key not in LEARNER_EXPERIMENTS:
                    continue
                if not ({"rollout", "imitate"} & set(stages)):
                    continue
                ro = _rollout_job(add, e.key, seed, ex)
                if "imitate" not in stages:
                    continue
                learners = [("sac", None)]
                if "learner" in ablations and e.key in PAPER_ABLATIONS["learner"].experiments:
                    learners.append(("ppo", None))
                if "expert-buffer" in ablations and e.key in PAPER_ABLATIONS["expert-buffer"].experiments:
                    learners.append(("sac", matrix.imitation_for(profile).ablation_expert_buffer))
                for learner, buf in learners:
                    lj, llabel = _learner_job(add, e.key, learner, buf, seed, profile, trainer, ro)
                    evaluate(lj, e.key, llabel)
    return add.expansion()


def _check_trainer(trainer: str | None) -> None:
    if trainer is not None and trainer not in TRAINERS:
        raise UserError(f"unknown trainer {trainer!r}; known: {', '.join(TRAINERS)}")


class _Adder:
    """:func:`add_job` for one expansion: the jobs it queued or found, and how many were new."""

    def __init__(self, store: Store, max_attempts: int) -> None:
        self.store, self.max_attempts = store, max_attempts
        self.ids: list[int] = []
        self.created = 0

    def __call__(self, *a, **k) -> int:
        jid, new = add_job(self.store, *a, max_attempts=self.max_attempts, **k)
        self.ids.append(jid)
        self.created += new
        return jid

    def expansion(self) -> Expansion:
        return Expansion(self.ids, self.created)


# the jobs of one run each, as expand and queue_missing queue them (``add``: add_job less its store)
def _pd_job(add, exp: str, profile: str) -> int:
    return add("evaluate", exp, f"evaluate pd exp {exp}", {"exp": exp, "profile": profile, "controller": "pd"})


def _evaluate_job(add, exp: str, label: str, profile: str, target: int) -> int:
    return add("evaluate", exp, f"evaluate {label}", {"exp": exp, "profile": profile, "of": "dependency"},
               deps=[target])


def _expert_job(add, store: Store, matrix: Matrix, exp: str, algo: str, reward: str | None, seed: int, profile: str,
                trainer: str | None) -> tuple[int, str]:
    """The expert job of this config (added as done when a finished run of it exists); (id, label)."""
    from capctl import pipeline

    spec = {"exp": exp, "algo": algo, "reward": reward, "seed": seed, "profile": profile}
    kind = matrix.algorithm(algo).kind
    t = _job_trainer(trainer, pipeline.default_trainer(kind) if kind == "sac" else None)
    if t is not None:
        spec["trainer"] = t
    cfg = pipeline.expert_config(matrix, exp, algo, reward, seed, profile, None, t)
    done = repo.find_run(store, repo.config_hash(cfg), "expert", ["finished"])
    label = f"expert {algo}{'/' + reward if reward else ''} exp {exp} seed {seed}{f' ({t})' if t else ''}"
    return add("expert", exp, label, spec, done_run=done.id if done else None), label


def _rollout_job(add, exp: str, seed: int, expert_job: int) -> int:
    return add("rollout", exp, f"rollout exp {exp} seed {seed}", {"exp": exp, "seed": seed}, deps=[expert_job])


def _learner_job(add, exp: str, learner: str, buf: int | None, seed: int, profile: str, trainer: str | None,
                 rollout_job: int) -> tuple[int, str]:
    from capctl import pipeline

    lspec = {"exp": exp, "method": "gail", "learner": learner, "expert_buffer": buf, "seed": seed,
             "profile": profile}
    lt = _job_trainer(trainer, pipeline.default_learner_trainer("gail", learner) if learner == "sac" else None)
    if lt is not None:
        lspec["trainer"] = lt
    label = f"gail-{learner}{f' buffer {buf}' if buf else ''} exp {exp} seed {seed}{f' ({lt})' if lt else ''}"
    return add("imitate", exp, label, lspec, deps=[rollout_job]), label


def queue_missing(store: Store, matrix: Matrix, missing: Iterable[Any], *, profile: str, seeds: Sequence[int] = (0,),
                  max_attempts: int = 3, trainer: str | None = None) -> Expansion:
    """Queue exactly the runs a report lacks (its ``Missing`` entries, :mod:`capctl.report.tables`).

    A finished run that lacks only its evaluation at T gets an evaluation job of that run; a row with
    no finished run, the jobs that make one (for each of ``seeds``: a learner's expert and rollouts
    are reused where they exist); an interrupted, failed or stale run, the job that resumes it (its
    seed). A row whose run is still running, or that is no run of a role, queues nothing. Idempotent."""
    _check_trainer(trainer)
    matrix.profile(profile)
    add = _Adder(store, max_attempts)

    for m in missing:
        role = m.role
        if role is None or not m.commands:  # not a run of a role, or one still running
            continue
        run = repo.get_run(store, m.run_id) if getattr(m, "run_id", None) is not None else None
        if run is not None and run.status == "finished":  # made; only its evaluation at T is missing
            add("evaluate", m.exp, f"evaluate {run.kind} run {run.id}",
                {"exp": m.exp, "profile": run.profile, "run": run.id})
            continue
        if role.kind == "pd":
            _pd_job(add, m.exp, profile)
            continue
        # a broken run is resumed by the job of its own config (its seed and trainer)
        t = run.config.get("trainer") if run is not None else trainer
        for seed in ([run.seed or 0] if run is not None else seeds):
            if role.kind == "expert":
                algo = next((n for n, a in matrix.algorithms.items() if a.kind == role.algo), role.algo)
                reward = None if role.reward == matrix.env.reward_name else role.reward
                ex, label = _expert_job(add, store, matrix, m.exp, algo, reward, seed, profile, t)
                _evaluate_job(add, m.exp, label, profile, ex)
            else:
                ex, _ = _expert_job(add, store, matrix, m.exp, "sac", None, seed, profile, trainer)
                lj, label = _learner_job(add, m.exp, role.learner, role.expert_buffer, seed, profile, t,
                                         _rollout_job(add, m.exp, seed, ex))
                _evaluate_job(add, m.exp, label, profile, lj)
    return add.expansion()


def _job_trainer(asked: str | None, default: str | None) -> str | None:
    """The trainer a job records: none for its default (so that jobs queued before trainers were
    part of a job keep their keys) or where the run has a single trainer (``default`` None)."""
    if asked is None or default is None or asked == default:
        return None
    return asked


# ------------------------------------------------------------------------------------ claiming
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


# ------------------------------------------------------------------------------------ running
def _dep_run(store: Store, job: Job) -> int:
    with store.session() as s:
        runs = list(s.scalars(select(Job.run_id).join(JobDep, JobDep.depends_on == Job.id)
                              .where(JobDep.job_id == job.id)))
    if len(runs) != 1 or runs[0] is None:
        raise RuntimeError(f"job {job.id} needs exactly one finished dependency, found {runs}")
    return runs[0]


def run_job(store: Store, matrix: Matrix, job: Job) -> int | None:
    """Execute one job through the pipeline; the run id it produced."""
    from capctl import pipeline

    sp = job.spec
    if job.stage == "expert":
        if sp.get("trainer") == "lockstep":  # a lockstep job alone: a lockstep group of one
            return pipeline.train_experts_lockstep(store, matrix, pairs=[(sp["exp"], sp["seed"])], algo=sp["algo"],
                                                   reward=sp["reward"], profile=sp["profile"],
                                                   timesteps=sp.get("timesteps"), resume="auto")[0].run_id
        return pipeline.train_expert(store, matrix, exp=sp["exp"], algo=sp["algo"], reward=sp["reward"],
                                     seed=sp["seed"], profile=sp["profile"], timesteps=sp.get("timesteps"),
                                     resume="auto", trainer=sp.get("trainer")).run_id
    if job.stage == "rollout":
        return pipeline.rollout(store, matrix, exp=sp["exp"], run_id=_dep_run(store, job), seed=sp["seed"])[0]
    if job.stage == "imitate":
        return pipeline.imitate(store, matrix, exp=sp["exp"], method=sp["method"], learner=sp["learner"],
                                expert_buffer=sp["expert_buffer"], seed=sp["seed"], profile=sp["profile"],
                                rollout_run=_dep_run(store, job), resume="auto", trainer=sp.get("trainer")).run_id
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
    learner jobs of the same profile and budget override (their generators' preset is their experts',
    the profile's SAC; any expert buffer: the discriminators stay separate). Only jobs queued with
    the lockstep trainer: any other job trains alone, as its trainer says."""
    sp = job.spec
    if sp.get("trainer") != "lockstep":
        return None
    if job.stage == "imitate" and sp.get("method") == "gail" and sp.get("learner") == "sac":
        return ("imitate", sp["profile"], sp.get("timesteps"))
    if job.stage != "expert" or sp.get("algo") != "sac":
        return None
    return (sp["algo"], sp.get("reward"), sp["profile"], sp.get("timesteps"))


def claim_lockstep(store: Store, worker: str, first: Job, limit: int) -> list[Job]:
    """``first`` plus up to ``limit - 1`` more ready jobs of its stage that can train in lockstep with it."""
    key = _lockstep_key(first)
    group = [first]
    if key is None:
        return group
    with store.session() as s:
        candidates = list(s.scalars(_ready_query().where(Job.stage == first.stage).limit(200)))
    for jid in candidates:
        if len(group) >= limit:
            break
        job = _take(store, jid, worker, want=lambda j: _lockstep_key(j) == key)
        if job is not None:
            group.append(job)
    return group


def _recorded(store: Store, jobs: Sequence[Job], heartbeat_s: float,
              work: Callable[[], Sequence[int | None]]) -> list[tuple[str, str]]:
    """Run ``work`` (the run id of each job) with the jobs' heartbeats and record each job's outcome:
    (new status, run or error text); an exception fails every job of the call, and any run this
    process left running (one that failed while being set up) is marked failed with the error.
    Ctrl-C or SIGTERM hands the jobs back at once (their runs are marked interrupted) and re-raises."""
    beats = [_Beat(store, j.id, heartbeat_s, j.worker) for j in jobs]
    for b in beats:
        b.start()
    try:
        run_ids = work()
    except KeyboardInterrupt:
        repo.end_own_runs(store, "interrupted", "interrupted (Ctrl-C or SIGTERM)")
        for j in jobs:
            hand_back(store, j.id, j.worker, f"worker {j.worker} was stopped (SIGTERM or Ctrl-C); handed back")
        raise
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
                profile=sp["profile"], timesteps=sp.get("timesteps"), resume="auto")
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
         on_event: Callable[[str, Job, str], None] | None = None, lockstep: int = 1) -> int:
    """A worker: claim and run ready jobs until none is left (and none is running); jobs done.

    ``lockstep > 1``: a claimed SAC expert job (or GAIL-SAC learner job) takes up to ``lockstep - 1``
    more ready compatible jobs of its stage with it, and they train together in one process
    (:func:`execute_lockstep`).
    """
    check_timing(stale_after_s, heartbeat_s)
    import torch

    torch.set_num_threads(1)
    worker = worker or repo.process_name()
    from capctl.pipeline import sigterm_as_interrupt

    with sigterm_as_interrupt():  # SIGTERM unwinds the worker like Ctrl-C: its job is handed back at once
        return _work_loop(store, matrix, worker, stale_after_s, heartbeat_s, poll_s, until_idle, on_event, lockstep)


def _work_loop(store: Store, matrix: Matrix, worker: str, stale_after_s: float, heartbeat_s: float, poll_s: float,
               until_idle: bool, on_event, lockstep: int) -> int:
    n = 0
    while True:
        job = claim(store, worker, stale_after_s)
        if job is None:
            if not until_idle:
                time.sleep(poll_s)
                continue
            if drained(store):
                return n
            time.sleep(poll_s)  # dependencies still running in other workers
            continue
        group = claim_lockstep(store, worker, job, lockstep) if lockstep > 1 else [job]
        for j in group:
            if on_event:
                on_event("start", j, "" if len(group) == 1 else f"lockstep x{len(group)}")
        results = execute_lockstep(store, matrix, group, heartbeat_s)
        for j, (status, detail) in zip(group, results):
            n += status == "done"
            if on_event:
                on_event("retry" if status == "queued" else status, j, detail)


def execute(store: Store, matrix: Matrix, job: Job, heartbeat_s: float = 10.0) -> tuple[str, str]:
    """Run a claimed job with heartbeats and record the outcome: (new status, run or error text)."""
    return _recorded(store, [job], heartbeat_s, lambda: [run_job(store, matrix, job)])[0]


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


# ------------------------------------------------------------------------------------ progress (capctl run)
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
    second heartbeat, it is the run's average since it started."""

    def __init__(self) -> None:
        self._first: dict[int, tuple[Any, int]] = {}

    def sample(self, store: Store) -> QueueProgress:
        from capctl.store.models import Experiment, Run

        counts: dict[str, int] = {}
        for c in status_counts(store).values():
            for k, v in c.items():
                counts[k] = counts.get(k, 0) + v
        with store.session() as s:
            running = list(s.scalars(select(Job).where(Job.status == "running").order_by(Job.id)))
            runs = list(s.execute(select(Run, Experiment.key).join(Experiment, Run.experiment_id == Experiment.id)
                                  .where(Run.status == "running").order_by(Run.id.desc())))
        out = []
        for j in running:
            run = next((r for r, key in runs if f"{r.host}:{r.pid}" == j.worker and r.kind == RUN_KIND.get(j.stage)
                        and key == j.experiment and j.spec.get("seed", r.seed) == r.seed), None)
            out.append(self._progress(j, run))
        return QueueProgress(counts, out)

    def _progress(self, job: Job, run) -> JobProgress:
        if run is None:
            return JobProgress(job.id, job.label, job.worker)
        steps, total, beat = run.timesteps_done or 0, run.total_timesteps, run.heartbeat_at
        first = self._first.setdefault(run.id, (beat, steps))
        rate = None
        if beat is not None and first[0] is not None and beat > first[0] and steps > first[1]:
            rate = (steps - first[1]) / (beat - first[0]).total_seconds()
        elif beat is not None and beat > run.started_at and steps:
            rate = steps / (beat - run.started_at).total_seconds()
        eta = (total - steps) / rate if rate and total and total >= steps else None
        return JobProgress(job.id, job.label, job.worker, run.id, steps, total, rate, eta)
