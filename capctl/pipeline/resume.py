"""Resuming a run by its id (``capctl runs resume ID``): the arguments that made an interrupted
expert or learner, read back from its recorded config, through the call the queue makes for it.

A run resumes only as itself: the config those arguments make now must be the run's own (the
same hash), else the matrix or capctl changed under it and a resume would train another identity
into its row; and only the newest interrupted run of its config (the one a resume continues)."""

from __future__ import annotations

from typing import Any

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.pipeline.experts import expert_config, train_expert
from capctl.pipeline.learners import imitate, learner_config
from capctl.pipeline.runs import Progress, TrainOutcome
from capctl.runs import spec_of
from capctl.store import repo
from capctl.store.db import Store

RESUMABLE = ("interrupted", "failed", "stale")


def resume_args(store: Store, matrix: Matrix, run_id: int) -> tuple[str, dict[str, Any]]:
    """``(kind, arguments)`` of the :func:`train_expert` or :func:`imitate` call that resumes run
    ``run_id``; a :class:`UserError` saying why where it cannot be resumed (nothing is written)."""
    repo.mark_stale_runs(store)
    run = repo.get_run(store, run_id)
    if run.kind not in ("expert", "learner"):
        raise UserError(f"run {run_id} is {'an' if run.kind[0] in 'aeiou' else 'a'} {run.kind} run: only experts and "
                        "learners train, and resume")
    if run.status == "finished":
        raise UserError(f"run {run_id} is finished: nothing to resume")
    if run.status not in RESUMABLE:
        raise UserError(f"run {run_id} is {run.status} (process {run.pid} on {run.host}): it resumes once that "
                        "process is gone")
    spec = spec_of(run.kind, run.config)
    if run.kind == "expert":
        args: dict[str, Any] = dict(exp=spec.experiment, algo=spec.algo.name, reward=spec.reward, seed=spec.seed,
                                    profile=spec.profile, timesteps=spec.total_timesteps, trainer=spec.trainer)
        cfg = expert_config(matrix, args["exp"], args["algo"], args["reward"], args["seed"], args["profile"],
                            args["timesteps"], args["trainer"])
    else:
        gail_sac = spec.method == "gail" and spec.learner == "sac"
        args = dict(exp=spec.experiment, method=spec.method, learner=spec.learner or "sac",
                    expert_buffer=spec.expert_buffer, seed=spec.seed, profile=spec.profile,
                    timesteps=spec.total_timesteps, rollout_run=spec.rollout_run,
                    trainer=spec.trainer if gail_sac else None)
        cfg, _ = learner_config(store, matrix, **args)
    if repo.config_hash(cfg) != run.config_hash:
        raise UserError(f"run {run_id} is not what its arguments make now (the experiments.toml or capctl in use "
                        f"changed under it since commit {run.git_commit or 'unknown'}): a resume would train "
                        "another identity; resume it with the matrix and capctl it started with")
    newest = repo.find_run(store, run.config_hash, run.kind, list(RESUMABLE))
    if newest is not None and newest.id != run_id:
        raise UserError(f"run {newest.id} is a newer interrupted run of the same config, and a resume continues "
                        f"that one: capctl runs resume {newest.id}")
    return run.kind, args


def resume_run(store: Store, matrix: Matrix, run_id: int, progress: Progress | None = None) -> TrainOutcome:
    """Resume interrupted (failed, stale) expert or learner run ``run_id`` from its newest valid
    checkpoint, as itself (:func:`resume_args`)."""
    kind, args = resume_args(store, matrix, run_id)
    call = train_expert if kind == "expert" else imitate
    return call(store, matrix, **args, resume=True, progress=progress)
