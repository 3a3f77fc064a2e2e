"""The matrix as jobs: which runs the pipeline of an experiment needs, queued with their dependencies
(idempotent: a job is keyed by its stage, arguments and dependencies)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.paper import ABLATIONS as PAPER_ABLATIONS
from capctl.paper import LEARNER_EXPERIMENTS
from capctl.store import repo
from capctl.store.db import Store, utcnow
from capctl.store.models import Job, JobDep

STAGES = ("expert", "rollout", "imitate", "evaluate")
TRAINERS = ("lean", "lockstep", "sb3")
ABLATIONS = ("algo", "reward", "learner", "expert-buffer")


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
    from capctl import pipeline

    if trainer is not None and trainer not in TRAINERS:
        raise UserError(f"unknown trainer {trainer!r}; known: {', '.join(TRAINERS)}")

    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; known: {', '.join(STAGES)}")
    bad = [a for a in ablations if a not in ABLATIONS]
    if bad:
        raise UserError(f"unknown ablation(s) {', '.join(bad)}; known: {', '.join(ABLATIONS)}")
    matrix.profile(profile)
    ids: list[int] = []
    created = 0

    def add(*a, **k) -> int:
        nonlocal created
        jid, new = add_job(store, *a, max_attempts=max_attempts, **k)
        ids.append(jid)
        created += new
        return jid

    def evaluate(target: int, key: str, label: str) -> None:
        if "evaluate" in stages:
            add("evaluate", key, f"evaluate {label}", {"exp": key, "profile": profile, "of": "dependency"},
                deps=[target])

    for key in experiments:
        e = matrix.experiment(key)
        if baseline and "evaluate" in stages:
            add("evaluate", e.key, f"evaluate pd exp {e.key}", {"exp": e.key, "profile": profile, "controller": "pd"})
        for seed in seeds:
            variants = [("sac", None)]  # the paper's rules (capctl.paper) say which experiment gets which run
            if "algo" in ablations and e.key in PAPER_ABLATIONS["algo"].experiments:
                variants.append(("ddpg", None))
            if "reward" in ablations and e.key in PAPER_ABLATIONS["reward"].experiments:
                variants.append(("sac", "previous"))
            for algo, reward in variants:
                if not ({"expert", "rollout", "imitate"} & set(stages)) and "evaluate" not in stages:
                    continue
                spec = {"exp": e.key, "algo": algo, "reward": reward, "seed": seed, "profile": profile}
                kind = matrix.algorithm(algo).kind
                t = _job_trainer(trainer, pipeline.default_trainer(kind) if kind == "sac" else None)
                if t is not None:
                    spec["trainer"] = t
                cfg = pipeline.expert_config(matrix, e.key, algo, reward, seed, profile, None, t)
                done = repo.find_run(store, repo.config_hash(cfg), "expert", ["finished"])
                label = f"expert {algo}{'/' + reward if reward else ''} exp {e.key} seed {seed}{f' ({t})' if t else ''}"
                ex = add("expert", e.key, label, spec, done_run=done.id if done else None)
                evaluate(ex, e.key, label)
                if algo != "sac" or reward is not None or e.key not in LEARNER_EXPERIMENTS:
                    continue
                if not ({"rollout", "imitate"} & set(stages)):
                    continue
                ro = add("rollout", e.key, f"rollout exp {e.key} seed {seed}", {"exp": e.key, "seed": seed}, deps=[ex])
                if "imitate" not in stages:
                    continue
                learners = [("sac", None)]
                if "learner" in ablations and e.key in PAPER_ABLATIONS["learner"].experiments:
                    learners.append(("ppo", None))
                if "expert-buffer" in ablations and e.key in PAPER_ABLATIONS["expert-buffer"].experiments:
                    learners.append(("sac", matrix.imitation_for(profile).ablation_expert_buffer))
                for learner, buf in learners:
                    lspec = {"exp": e.key, "method": "gail", "learner": learner, "expert_buffer": buf, "seed": seed,
                             "profile": profile}
                    lt = _job_trainer(trainer, pipeline.default_learner_trainer("gail", learner)
                                      if learner == "sac" else None)
                    if lt is not None:
                        lspec["trainer"] = lt
                    llabel = (f"gail-{learner}{f' buffer {buf}' if buf else ''} exp {e.key} seed {seed}"
                              f"{f' ({lt})' if lt else ''}")
                    lj = add("imitate", e.key, llabel, lspec, deps=[ro])
                    evaluate(lj, e.key, llabel)
    return Expansion(ids, created)


def _job_trainer(asked: str | None, default: str | None) -> str | None:
    """The trainer a job records: none for its default (so that jobs queued before trainers were
    part of a job keep their keys) or where the run has a single trainer (``default`` None)."""
    if asked is None or default is None or asked == default:
        return None
    return asked
