"""The matrix as jobs: which runs the pipeline of an experiment needs, queued with their dependencies
(idempotent: a job is keyed by its stage, arguments and dependencies, and a done job whose run is not
what those arguments make now is superseded by the job of the new config)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.paper import ABLATIONS as PAPER_ABLATIONS
from capctl.paper import LEARNER_EXPERIMENTS
from capctl.queue.runjobs import (
    JOB_DDPG_TRAINER,
    JOB_LEARNER_TRAINER,
    add_job,
    evaluate_job,
    expert_job,
    job_expert_trainer,
    job_learner_trainer,
    learner_job,
    pd_job,
    rollout_job,
)
from capctl.runs import spec_of
from capctl.store import jobs, repo
from capctl.store.db import Store

__all__ = ["ABLATIONS", "JOB_DDPG_TRAINER", "JOB_LEARNER_TRAINER", "LEARNER_TRAINERS", "STAGES", "TRAINERS",
           "Expansion", "add_job", "dequeue", "expand", "job_expert_trainer", "job_learner_trainer",
           "parse_experiments", "queue_missing"]

STAGES = ("expert", "rollout", "imitate", "evaluate")
TRAINERS = ("lean", "lockstep", "sb3")
#: a GAIL-SAC learner's trainers in a job: the experts', ``lean-sb3adam`` (the lean update with SB3's
#: per-tensor Adam: SB3's learner bit for bit, docs/imitation.md) and ``lockstep-sb3adam`` (that
#: update stacked, as ``lockstep`` stacks the fused one), which experts do not have
LEARNER_TRAINERS = (*TRAINERS, "lean-sb3adam", "lockstep-sb3adam")
ABLATIONS = ("algo", "reward", "learner", "expert-buffer")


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
    #: of the jobs created, those added as done (their runs are stored: an imported bundle's)
    created_done: int = 0
    #: of the jobs already there, queued ones now done: their runs were stored since they were queued
    #: (a bundle imported after them, a run trained outside the queue)
    found_done: int = 0


def expand(store: Store, matrix: Matrix, *, experiments: Sequence[str], stages: Sequence[str] = STAGES,
           ablations: Sequence[str] = (), seeds: Sequence[int] = (0,), profile: str = "quick",
           baseline: bool = True, max_attempts: int = 3, trainer: str | None = None,
           learner_trainer: str | None = None, timesteps: int | None = None,
           variants_only: bool = False) -> Expansion:
    """Queue the pipeline for these experiments (idempotent: queuing twice adds nothing).

    ``trainer`` fixes how the SAC experts and GAIL-SAC learners train (``lean``, ``lockstep``,
    ``sb3``; None: each one's default, :func:`capctl.pipeline.default_trainer`). It is part of the
    job, so the run a job makes never depends on the worker that claims it: only ``lockstep`` jobs
    train together under ``capctl run --lockstep N``, and one of them alone is a lockstep group of one.
    DDPG experts train alone, with SB3's own update under ``sb3`` and LeanDDPG (SB3's DDPG bit for
    bit) under any other; GAIL-PPO learners have one trainer and ignore it. ``learner_trainer``
    (default: ``trainer``) is the GAIL-SAC learners' alone, and may also be ``lean-sb3adam``.
    ``timesteps`` overrides the experts' budget (not the learners': a learner of such an expert trains
    the profile's); it is part of each expert job and of its run's config, so those experts are runs of
    their own identity beside the profile's. ``variants_only``: the ablations' variant runs only (DDPG
    and previous-reward experts, PPO and smaller-buffer learners, their evaluations), not the matrix's
    own runs beside them; the jobs a variant reads (the SAC expert and its rollouts of a learner
    variant) are still found, or queued.
    """
    if variants_only and not ablations:
        raise UserError("variants only: the ablations' variant runs, and no ablation is named")
    if timesteps is not None and timesteps <= 0:
        raise UserError(f"timesteps must be > 0, got {timesteps}")
    lt = _check_trainer(trainer, learner_trainer)
    _check_stages(stages)
    bad = [a for a in ablations if a not in ABLATIONS]
    if bad:
        raise UserError(f"unknown ablation(s) {', '.join(bad)}; known: {', '.join(ABLATIONS)}")
    matrix.profile(profile)
    add = _Adder(store, max_attempts)

    def evaluate(target: int, key: str, label: str) -> None:
        if "evaluate" in stages:
            evaluate_job(add, store, matrix, key, label, profile, target)

    for key in experiments:
        e = matrix.experiment(key)
        if baseline and "evaluate" in stages and not variants_only:
            pd_job(add, store, matrix, e.key, profile)
        # the paper's rules (capctl.paper) say which experiment gets which run
        learner_variants = []
        if "learner" in ablations and e.key in PAPER_ABLATIONS["learner"].experiments:
            learner_variants.append(("ppo", None))
        if "expert-buffer" in ablations and e.key in PAPER_ABLATIONS["expert-buffer"].experiments:
            learner_variants.append(("sac", matrix.imitation_for(profile).ablation_expert_buffer))
        learners = learner_variants if variants_only else [("sac", None), *learner_variants]
        for seed in seeds:
            variants = [("sac", None)]
            if "algo" in ablations and e.key in PAPER_ABLATIONS["algo"].experiments:
                variants.append(("ddpg", None))
            if "reward" in ablations and e.key in PAPER_ABLATIONS["reward"].experiments:
                variants.append(("sac", "previous"))
            for algo, reward in variants:
                if not ({"expert", "rollout", "imitate"} & set(stages)) and "evaluate" not in stages:
                    continue
                own = (algo, reward) == ("sac", None)  # the matrix's own expert, not a variant
                if own and variants_only and not (learners and e.key in LEARNER_EXPERIMENTS and "imitate" in stages):
                    continue
                ex, label = expert_job(add, store, matrix, e.key, algo, reward, seed, profile, trainer, timesteps)
                if not (own and variants_only):
                    evaluate(ex, e.key, label)
                if algo != "sac" or reward is not None or e.key not in LEARNER_EXPERIMENTS:
                    continue
                if not ({"rollout", "imitate"} & set(stages)):
                    continue
                ro = rollout_job(add, store, matrix, e.key, seed, ex)
                if "imitate" not in stages:
                    continue
                for learner, buf in learners:
                    lj, llabel = learner_job(add, store, matrix, e.key, learner, buf, seed, profile, lt, ro)
                    evaluate(lj, e.key, llabel)
    return add.expansion()


def _check_stages(stages: Iterable[str]) -> None:
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; known: {', '.join(STAGES)}")


def _check_trainer(trainer: str | None, learner_trainer: str | None = None) -> str | None:
    """Refuse an unknown trainer (before anything is queued); the learners' trainer."""
    if trainer is not None and trainer not in TRAINERS:
        hint = (f"; {trainer} is a GAIL-SAC learner's trainer (experts have none): make it the learners' "
                f"(`capctl queue --learner-trainer {trainer}`)" if trainer in LEARNER_TRAINERS else "")
        raise UserError(f"unknown trainer {trainer!r}; known: {', '.join(TRAINERS)}{hint}")
    if learner_trainer is not None and learner_trainer not in LEARNER_TRAINERS:
        raise UserError(f"unknown learner trainer {learner_trainer!r}; known: {', '.join(LEARNER_TRAINERS)}")
    return learner_trainer if learner_trainer is not None else trainer


class _Adder:
    """:func:`add_job` for one expansion: the jobs it queued or found, and how many were new. A queued
    job it finds whose run is stored now is marked done with it (:func:`capctl.store.jobs.found_done`),
    so that its dependents' identities are known within this expansion and ``capctl status`` counts
    only the work left."""

    def __init__(self, store: Store, max_attempts: int) -> None:
        self.store, self.max_attempts = store, max_attempts
        self.ids: list[int] = []
        self.created = self.created_done = self.found_done = 0

    def __call__(self, *a, **k) -> int:
        jid, new = add_job(self.store, *a, max_attempts=self.max_attempts, **k)
        self.ids.append(jid)
        done_run = k.get("done_run")
        if new:
            self.created += 1
            self.created_done += done_run is not None
        elif done_run is not None and jobs.found_done(self.store, jid, done_run):
            self.found_done += 1
        return jid

    def expansion(self) -> Expansion:
        return Expansion(self.ids, self.created, self.created_done, self.found_done)


def queue_missing(store: Store, matrix: Matrix, missing: Iterable[Any], *, profile: str, seeds: Sequence[int] = (0,),
                  max_attempts: int = 3, trainer: str | None = None,
                  learner_trainer: str | None = None) -> Expansion:
    """Queue exactly the runs a report lacks (its ``Missing`` entries, :mod:`capctl.report.tables`).

    A finished run that lacks only its evaluation at T gets an evaluation job of that run; a row with
    no finished run, the jobs that make one (for each of ``seeds``: a learner's expert and rollouts
    are reused where they exist); an interrupted, failed or stale run, the job that resumes it (its
    seed). A row whose run is still running, or that is no run of a role, queues nothing. Idempotent.
    ``trainer`` and ``learner_trainer`` as for :func:`expand`."""
    lt = _check_trainer(trainer, learner_trainer)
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
            pd_job(add, store, matrix, m.exp, profile)
            continue
        # a broken run is resumed by the job of its own config (its seed and trainer: SB3's own, which
        # a run records as no trainer, is named in the job, since the queue's default is lean)
        t = spec_of(run.kind, run.config).trainer if run is not None else (trainer if role.kind == "expert" else lt)
        for seed in ([run.seed or 0] if run is not None else seeds):
            if role.kind == "expert":
                algo = next((n for n, a in matrix.algorithms.items() if a.kind == role.algo), role.algo)
                reward = None if role.reward == matrix.env.reward_name else role.reward
                ex, label = expert_job(add, store, matrix, m.exp, algo, reward, seed, profile, t)
                evaluate_job(add, store, matrix, m.exp, label, profile, ex)
            else:
                ex, _ = expert_job(add, store, matrix, m.exp, "sac", None, seed, profile, trainer)
                lj, label = learner_job(add, store, matrix, m.exp, role.learner, role.expert_buffer, seed, profile,
                                        t, rollout_job(add, store, matrix, m.exp, seed, ex))
                evaluate_job(add, store, matrix, m.exp, label, profile, lj)
    return add.expansion()


def dequeue(store: Store, matrix: Matrix, *, job_ids: Sequence[int] | None = None,
            experiments: Sequence[str] | None = None, stages: Sequence[str] | None = None,
            dry_run: bool = False) -> list[Any]:
    """Take queued jobs off the queue: those that match every filter given (job ids, experiment keys,
    stages), and every queued job that depends on one of them, since it could never run. The jobs
    removed (or, with ``dry_run``, those that would be), by id.

    Only queued jobs go: a running, done or failed job named by id is refused (nothing removed), and
    no run or file is touched: a job handed back with its run interrupted leaves that run as it is,
    so queuing the same job again (the same key) resumes it. Removing is all or nothing."""
    if job_ids is None and experiments is None and stages is None:
        raise UserError("say which queued jobs to remove: job ids, experiments and/or stages")
    _check_stages(stages or ())
    every = {j.id: j for j in jobs.all_jobs(store)}
    for jid in job_ids or ():
        job = every.get(jid)
        if job is None:
            raise UserError(f"no job {jid} in the queue")
        if job.status != "queued":
            hint = "stop its worker first (it hands the job back)" if job.status == "running" else "only queued jobs go"
            raise UserError(f"job {jid} ({job.label}) is {job.status}: {hint}; nothing removed")
    keys = None if experiments is None else {matrix.experiment(k).key for k in experiments}
    chosen = [j for j in every.values() if j.status == "queued"
              and (job_ids is None or j.id in job_ids) and (keys is None or j.experiment in keys)
              and (stages is None or j.stage in stages)]
    after = jobs.dependents(store, [j.id for j in chosen])
    held = {jid: st for jid, st in after.items() if st != "queued"}
    if held:  # a job runs only when its dependencies are done, so this means the queue was changed by hand
        raise UserError(f"job(s) {', '.join(map(str, sorted(held)))} depend on the jobs named but are not queued; "
                        "nothing removed")
    ids = sorted({j.id for j in chosen} | set(after))
    if ids and not dry_run and not jobs.remove_queued(store, ids):
        raise UserError("the queue changed meanwhile (a worker claimed one of these jobs); nothing removed: "
                        "look again (capctl status) and repeat")
    return [every[i] for i in ids]
