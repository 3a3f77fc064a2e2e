"""The jobs of one run each, as :mod:`capctl.queue.expand` queues them: a job's key (its stage,
arguments and dependencies), the trainer it records, and where the run it makes is already stored
(an imported bundle's, a finished run of its config), the job added as done with that run, so that
``capctl status`` counts only the work left. ``add``: :func:`add_job` less its store."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

from capctl.config import Matrix, gail_round_steps
from capctl.store import jobs
from capctl.store.db import Store

#: what a GAIL-SAC learner job that names no trainer trains with: the learners' default when the
#: trainer became part of a job. Jobs record any other trainer, the learners' default since issue 19
#: (``lean-sb3adam``) included, so a job queued before that change means what it meant then.
JOB_LEARNER_TRAINER = "lean"
#: what a DDPG expert job that names no trainer trains with: SB3's own update, DDPG's only trainer
#: until session 20. Jobs record the default since (``lean``: LeanDDPG, SB3's DDPG bit for bit), so a
#: job queued before means what it meant then.
JOB_DDPG_TRAINER = "sb3"


def _key(stage: str, spec: dict[str, Any], deps: Sequence[int]) -> str:
    blob = json.dumps({"stage": stage, "spec": spec, "deps": sorted(deps)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def add_job(store: Store, stage: str, experiment: str, label: str, spec: dict[str, Any],
            deps: Sequence[int] = (), max_attempts: int = 3, done_run: int | None = None,
            makes: str | None = None) -> tuple[int, bool]:
    """Queue a job (or find the identical one); ``(id, created)``. ``done_run`` adds it as done;
    ``makes`` (the config hash of the run it makes now) supersedes a done job of the same arguments
    whose run is of another config (:func:`capctl.store.jobs.add_job`)."""
    return jobs.add_job(store, _key(stage, spec, deps), stage, experiment, label, spec, deps=deps,
                        max_attempts=max_attempts, done_run=done_run, makes=makes)


def job_expert_trainer(matrix: Matrix, spec: dict[str, Any]) -> str | None:
    """The trainer an expert job's run trains with (``spec``: the job's): the one it names, else
    :data:`JOB_DDPG_TRAINER` for a DDPG expert, else None (SAC's default, which has not changed)."""
    if "trainer" in spec:
        return spec["trainer"]
    return None if matrix.algorithm(spec["algo"]).kind == "sac" else JOB_DDPG_TRAINER


def job_learner_trainer(spec: dict[str, Any]) -> str | None:
    """The trainer a learner job's run trains with (``spec``: the job's): the one it names, else
    :data:`JOB_LEARNER_TRAINER` for a GAIL-SAC learner, else None (the learner's only one)."""
    if "trainer" in spec:
        return spec["trainer"]
    return JOB_LEARNER_TRAINER if spec.get("method") == "gail" and spec.get("learner") == "sac" else None


def _job_trainer(asked: str | None, default: str | None) -> str | None:
    """The trainer a job records: none for its default (so that jobs queued before trainers were
    part of a job keep their keys) or where the run has a single trainer (``default`` None)."""
    if asked is None or default is None or asked == default:
        return None
    return asked


def _done_run(store: Store, job_id: int) -> int | None:
    """The run of job ``job_id`` where it is done, else None (its dependents' identity is not known yet)."""
    dep = jobs.get_job(store, job_id)
    return dep.run_id if dep is not None and dep.status == "done" else None


# an evaluation job whose evaluation is stored is added as done (the run a worker would return at
# once), so that ``capctl status`` counts only the work left, as it does for a finished expert
def pd_job(add, store: Store, matrix: Matrix, exp: str, profile: str) -> int:
    from capctl import pipeline

    makes, done = pipeline.evaluation_identity(store, matrix, exp=exp, controller="pd", profile=profile)
    return add("evaluate", exp, f"evaluate pd exp {exp}", {"exp": exp, "profile": profile, "controller": "pd"},
               done_run=done, makes=makes)


def evaluate_job(add, store: Store, matrix: Matrix, exp: str, label: str, profile: str, target: int) -> int:
    from capctl import pipeline

    run = _done_run(store, target)
    makes, done = (pipeline.evaluation_identity(store, matrix, run_id=run, profile=profile)
                   if run is not None else (None, None))
    return add("evaluate", exp, f"evaluate {label}", {"exp": exp, "profile": profile, "of": "dependency"},
               deps=[target], done_run=done, makes=makes)


def expert_job(add, store: Store, matrix: Matrix, exp: str, algo: str, reward: str | None, seed: int, profile: str,
                trainer: str | None, timesteps: int | None = None) -> tuple[int, str]:
    """The expert job of this config (added as done when a finished run of it exists); (id, label)."""
    from capctl import pipeline
    from capctl.pipeline.runs import stored_identity

    spec = {"exp": exp, "algo": algo, "reward": reward, "seed": seed, "profile": profile}
    if timesteps is not None:
        spec["timesteps"] = timesteps
    kind = matrix.algorithm(algo).kind
    if kind == "sac":
        t = _job_trainer(trainer, pipeline.default_trainer(kind))
    else:  # DDPG trains alone: lean (its default; also where SAC's experts train in lockstep) or sb3
        t = _job_trainer("sb3" if trainer == "sb3" else pipeline.default_trainer(kind), JOB_DDPG_TRAINER)
    if t is not None:
        spec["trainer"] = t
    makes, done = stored_identity(store, pipeline.expert_config(matrix, exp, algo, reward, seed, profile,
                                                                 timesteps, t), "expert")
    label = f"expert {algo}{'/' + reward if reward else ''} exp {exp} seed {seed}{f' ({t})' if t else ''}"
    if timesteps is not None:
        label += f" ({timesteps:,} steps)"
    # the budget is not in the job's arguments (the matrix says it when the job runs), so a change of
    # it reaches a done job through ``makes``: a job of the new budget, and new jobs downstream of it
    return add("expert", exp, label, spec, done_run=done, makes=makes), label


def rollout_job(add, store: Store, matrix: Matrix, exp: str, seed: int, expert_job: int) -> int:
    """The rollout job of the expert of ``expert_job`` (added as done where those rollouts are stored:
    an imported bundle's, so that ``capctl status`` counts only the work left)."""
    from capctl import pipeline

    expert = _done_run(store, expert_job)
    makes, done = (pipeline.rollout_identity(store, matrix, exp=exp, expert_run=expert, seed=seed)
                   if expert is not None else (None, None))
    return add("rollout", exp, f"rollout exp {exp} seed {seed}", {"exp": exp, "seed": seed}, deps=[expert_job],
               done_run=done, makes=makes)


def learner_job(add, store: Store, matrix: Matrix, exp: str, learner: str, buf: int | None, seed: int,
                profile: str, trainer: str | None, rollout_job: int) -> tuple[int, str]:
    """The learner job of these arguments on the rollouts of ``rollout_job`` (added as done where
    that learner is stored); (id, label)."""
    from capctl import pipeline

    lspec = {"exp": exp, "method": "gail", "learner": learner, "expert_buffer": buf, "seed": seed,
             "profile": profile}
    lt = (_job_trainer(trainer or pipeline.default_learner_trainer("gail", learner), JOB_LEARNER_TRAINER)
          if learner == "sac" else None)
    if lt is not None:
        lspec["trainer"] = lt
    label = f"gail-{learner}{f' buffer {buf}' if buf else ''} exp {exp} seed {seed}{f' ({lt})' if lt else ''}"
    round_steps = gail_round_steps(matrix.algorithm(learner), matrix.imitation_for(profile))
    if matrix.budget(exp, profile) < round_steps:
        # a profile whose budget is shorter than one GAIL round (smoke's 600 steps against a PPO
        # rollout of 2048) trains one round, as the report's command for this row says
        lspec["timesteps"] = round_steps
        label += f" ({round_steps} steps)"
    ro = _done_run(store, rollout_job)
    makes, done = (pipeline.learner_identity(store, matrix, exp=exp, method="gail", learner=learner,
                                             expert_buffer=buf, seed=seed, profile=profile,
                                             timesteps=lspec.get("timesteps"), rollout_run=ro,
                                             trainer=job_learner_trainer(lspec))
                   if ro is not None else (None, None))
    return add("imitate", exp, label, lspec, deps=[rollout_job], done_run=done, makes=makes), label
