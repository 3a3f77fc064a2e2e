"""Rollout runs: a finished expert's (or a controller's) demonstrations in imitation's format."""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

from capctl.config import Matrix, env_spec_from_dict, env_spec_to_dict
from capctl.errors import CapctlError, UserError
from capctl.evaluation.runner import make_controller
from capctl.pipeline.runs import RunRecorder, run_dir, start_run, stored_identity, warn
from capctl.pipeline.weights import _load_policy
from capctl.provenance import cpu
from capctl.runs import EnvRecord, RolloutSpec
from capctl.store import repo
from capctl.store.db import Store


def _latest_finished(store: Store, kind: str, exp_key: str, **where: Any):
    runs = [r for r in repo.list_runs(store, kind=kind, experiment_key=exp_key) if r.status == "finished"
            and all(getattr(r, k) == v for k, v in where.items())]
    return runs[-1] if runs else None


def rollout(store: Store, matrix: Matrix, *, exp: str, run_id: int | None = None, episodes: int | None = None,
            timesteps: int | None = None, seed: int = 0, force: bool = False, controller: str | None = None,
            profile: str = "quick", checkpoint: int | None = None) -> tuple[int, dict[str, Any], bool]:
    """Roll out a finished expert (deterministically) into imitation's format; (run id, stats, reused).

    ``controller="pd"`` rolls out the classical baseline instead (on the matrix's env of ``profile``):
    demonstrations from a controller that already points, for studying the imitation step on its own.
    Learners of such rollouts are never rows of the paper's tables (those imitate a SAC expert).
    ``checkpoint``: roll out the expert's checkpoint at that step instead of its model (recorded as
    ``expert_step``).
    """
    e = matrix.experiment(exp)
    if controller is not None:
        return _controller_rollout(store, matrix, e, controller, profile, episodes, timesteps, seed, force)
    expert, episodes, cfg = _expert_rollout(store, matrix, e.key, run_id, episodes, timesteps, seed, checkpoint)
    stored = None if force else _stored_rollout(store, cfg, matrix)
    if stored is not None:
        return stored
    spec = env_spec_from_dict(expert.config["env"], matrix.env.model_path.parent)
    policy = _load_policy(store, expert, matrix.env.model_path.parent, checkpoint)
    at = f"at{checkpoint}" if checkpoint is not None else ""
    rid = start_run(store, e, name=f"{e.label}__rollout__expert{expert.id}{at}__seed{seed}", kind="rollout",
                    config=cfg, seed=seed, algo=expert.algo, reward=expert.reward, profile=expert.profile,
                    parent_run_id=expert.id)
    return rid, _record_rollout(store, rid, e, policy, spec, seed, episodes, timesteps), False


def _expert_rollout(store: Store, matrix: Matrix, exp_key: str, run_id: int | None, episodes: int | None,
                    timesteps: int | None, seed: int, checkpoint: int | None):
    """(expert run, episodes, config) of a rollout of expert ``run_id`` (None: the newest finished SAC
    expert of ``exp_key``) with these arguments, the episodes defaulting to its profile's."""
    if run_id is not None:
        expert = repo.get_run(store, run_id)
        if expert.kind != "expert" or expert.status != "finished":
            raise UserError(f"run {run_id} is a {expert.status} {expert.kind} run, not a finished expert")
        if expert.experiment.key != exp_key:
            raise UserError(f"run {run_id} is an expert of experiment {expert.experiment.key}, not {exp_key}")
    else:
        expert = _latest_finished(store, "expert", exp_key, algo="sac", reward="refined")
        if expert is None:
            raise UserError(f"no finished SAC expert for experiment {exp_key}: train one with "
                            f"`capctl train expert --exp {exp_key}`")
    if episodes is None and timesteps is None:
        episodes = matrix.imitation_for(expert.profile or "quick").rollout_episodes
    if (episodes is not None and episodes <= 0) or (timesteps is not None and timesteps <= 0):
        raise UserError("episodes and timesteps must be > 0")
    cfg = rollout_config(exp_key, expert.id, expert.config["env"], episodes=episodes, timesteps=timesteps, seed=seed,
                         checkpoint=checkpoint)
    return expert, episodes, cfg


def rollout_identity(store: Store, matrix: Matrix, *, exp: str, expert_run: int, seed: int = 0
                     ) -> tuple[str | None, int | None]:
    """``(config hash, stored id)`` of the rollouts :func:`rollout` makes of finished expert run
    ``expert_run`` with its default episodes (the queue's rollout job): the hash None where the run is
    no finished expert of ``exp``, the id None where those rollouts are not stored."""
    try:
        _, _, cfg = _expert_rollout(store, matrix, exp, expert_run, None, None, seed, None)
    except UserError:
        return None, None
    return stored_identity(store, cfg, "rollout")


def rollout_config(exp_key: str, expert_run: int, env: dict[str, Any], *, episodes: int | None,
                   timesteps: int | None, seed: int, checkpoint: int | None = None) -> dict[str, Any]:
    """The resolved config (the identity) of a rollout of expert run ``expert_run``."""
    return RolloutSpec(experiment=exp_key, expert_run=expert_run, episodes=episodes, timesteps=timesteps, seed=seed,
                       env=EnvRecord.from_record(env),
                       expert_step=None if checkpoint is None else int(checkpoint)).to_record()


def _stored_rollout(store: Store, cfg: dict[str, Any], matrix: Matrix | None = None
                   ) -> tuple[int, dict[str, Any], bool] | None:
    """(run id, stats, True) of a finished rollout of exactly ``cfg``, else None.

    A stored run without its trajectories (imported from a bundle, which ships none) gets them
    remade into it (:func:`restore_rollout_files`) when ``matrix`` is given, so one identity stays
    one run.
    """
    done = repo.find_run(store, repo.config_hash(cfg), "rollout", ["finished"])
    if done is None:
        return None
    art = repo.latest_artifact(store, done.id, "rollouts")
    if art is None:
        if matrix is None:
            return None
        return done.id, restore_rollout_files(store, matrix, done), True
    return done.id, dict(art.meta or {}), True


def restore_rollout_files(store: Store, matrix: Matrix, ro) -> dict[str, Any]:
    """Remake the trajectories of finished rollout run ``ro`` that has none here, into the same run.

    A bundle ships no trajectories (docs/bundles.md): rollouts are deterministic, so they are made
    again from the shipped expert (or the controller) and the run's recorded config, and checked
    against the statistics the run recorded. A different count of episodes or transitions is an
    error, and nothing is added. Means that differ beyond the bundle's tolerance are a warning
    naming them and both CPUs: on another CPU the same code and packages differ in the last
    digits, and the paper's reward, whose "worse" term flips with them at a steady hold, turns
    those into whole units of return (docs/bundles.md). The files are kept, the artifact
    recording what was remade where. Returns the artifact's meta: the statistics, where they
    were remade, and which differ.
    """
    from filelock import FileLock

    art = repo.latest_artifact(store, ro.id, "rollouts")
    if art is not None:
        return dict(art.meta or {})
    spec_r = RolloutSpec.from_record(ro.config)
    path = run_dir(store, ro.id, f"{matrix.experiment(spec_r.experiment).label}-rollout") / "trajectories"
    # Two learners of this run (two queue workers, or two `capctl imitate`) may start at once: one
    # remakes while the other waits, then finds the artifact (before: both wrote the same files, and
    # the one reading them died of SIGBUS)
    with FileLock(path.with_name("trajectories.lock")):
        art = repo.latest_artifact(store, ro.id, "rollouts")
        if art is not None:
            return dict(art.meta or {})
        return _remake_rollout(store, matrix, ro, spec_r, path)


def _remake_rollout(store: Store, matrix: Matrix, ro, spec_r: RolloutSpec, path) -> dict[str, Any]:
    from capctl.agents.rollouts import generate_rollouts, save_rollouts
    from capctl.store.bundle import RESULT_TOLERANCE

    spec = env_spec_from_dict(ro.config["env"], matrix.env.model_path.parent)
    if spec_r.controller is not None:
        policy = make_controller(spec, spec_r.controller).act
    else:
        expert = repo.get_run(store, spec_r.expert_run)
        if spec_r.expert_step is not None and not repo.artifacts_of(store, expert.id, "checkpoint"):
            raise UserError(f"rollout run {ro.id} has no trajectories here, and they cannot be remade: it rolled "
                            f"out expert run {expert.id}'s checkpoint at step {spec_r.expert_step}, and this "
                            "database has none of its checkpoints (a bundle ships none)")
        policy = _load_policy(store, expert, matrix.env.model_path.parent, spec_r.expert_step)
    trajs, stats = generate_rollouts(policy, spec, seed=spec_r.seed, episodes=spec_r.episodes,
                                     timesteps=spec_r.timesteps)
    meta = asdict(stats)
    recorded = {n.removeprefix("rollout/"): v for _, n, v in repo.metrics_of(store, ro.id) if n.startswith("rollout/")}
    off = {k: f"{k} {float(meta[k]):.9g} (recorded {recorded[k]:.9g})" for k in sorted(recorded) if k in meta
           and not math.isclose(float(meta[k]), recorded[k], rel_tol=RESULT_TOLERANCE, abs_tol=RESULT_TOLERANCE)}
    where = f"made on {(ro.versions or {}).get('cpu', 'a CPU it did not record')}, remade on {cpu()}"
    if off.keys() & {"episodes", "transitions"}:
        raise CapctlError(f"rollout run {ro.id}'s trajectories, made again, are not the ones it recorded: "
                          f"{', '.join(off.values())}; nothing added ({where}; `capctl runs show {ro.id}` "
                          "lists the code and packages it recorded)")
    if off:
        warn(f"rollout run {ro.id}'s trajectories, made again, differ from what it recorded beyond "
             f"{RESULT_TOLERANCE:g}: {', '.join(off.values())} ({where}); kept")
    save_rollouts(trajs, path)  # whole or absent: a waiting learner never reads half a dataset
    meta = {**meta, "remade_on": cpu(), "differs_from_recorded": sorted(off)}
    repo.add_artifact(store, ro.id, "rollouts", path, meta=meta)
    return meta  # the artifact's, as a stored run's (remade or not) always is


def _controller_rollout(store: Store, matrix: Matrix, e, controller: str, profile: str, episodes: int | None,
                        timesteps: int | None, seed: int, force: bool) -> tuple[int, dict[str, Any], bool]:
    spec = matrix.env_spec(e.key, profile=profile)
    ctrl = make_controller(spec, controller)  # unknown names: a UserError listing the known ones
    if episodes is None and timesteps is None:
        episodes = matrix.imitation_for(profile).rollout_episodes
    if (episodes is not None and episodes <= 0) or (timesteps is not None and timesteps <= 0):
        raise UserError("episodes and timesteps must be > 0")
    cfg = RolloutSpec(experiment=e.key, expert_run=None, controller=controller, episodes=episodes,
                      timesteps=timesteps, seed=seed, env=EnvRecord.from_record(env_spec_to_dict(spec))).to_record()
    stored = None if force else _stored_rollout(store, cfg, matrix)
    if stored is not None:
        return stored
    rid = start_run(store, e, name=f"{e.label}__rollout__{controller}__seed{seed}", kind="rollout", config=cfg,
                    seed=seed, algo=controller, reward=spec.reward_name, profile=profile)
    return rid, _record_rollout(store, rid, e, ctrl.act, spec, seed, episodes, timesteps), False


def _record_rollout(store: Store, rid: int, e, policy, spec, seed: int, episodes: int | None,
                    timesteps: int | None) -> dict[str, Any]:
    from capctl.agents.rollouts import generate_rollouts, save_rollouts

    rec, done = RunRecorder(store, rid, trains=False), {"steps": 0}
    with rec.recording(lambda: done["steps"]):  # finished, interrupted or failed
        trajs, stats = generate_rollouts(policy, spec, seed=seed, episodes=episodes, timesteps=timesteps)
        path = run_dir(store, rid, f"{e.label}-rollout") / "trajectories"
        save_rollouts(trajs, path)
        meta = asdict(stats)
        repo.add_artifact(store, rid, "rollouts", path, meta=meta)
        rec.metrics(0, {f"rollout/{k}": float(v) for k, v in meta.items()})
        done["steps"] = stats.transitions
    return meta
