"""Learner runs: the config of a GAIL or BC learner of an expert's rollouts, its row, and its
training, alone or with others in lockstep (the GAIL rounds themselves: :mod:`capctl.pipeline.gail`)."""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from capctl.config import Matrix, env_spec_from_dict
from capctl.errors import UserError
from capctl.pipeline.gail import _gail_run, _GailRun
from capctl.pipeline.rollouts import restore_rollout_files
from capctl.pipeline.runs import Progress, RunRecorder, TrainOutcome, run_dir, start_run, stored_identity
from capctl.pipeline.selection import profile_selection
from capctl.runs import LOCKSTEP_GENERATOR, ExpertSpec, LearnerSpec, RolloutSpec
from capctl.store import repo
from capctl.store.db import Store

LEARNER_TRAINERS = {"sac": ("lean", "sb3", "lockstep", "lean-sb3adam", "lockstep-sb3adam"), "ppo": ("sb3",)}


def default_learner_trainer(method: str, learner: str) -> str | None:
    """The generator's trainer of a learner that names none: ``"lean-sb3adam"`` for GAIL-SAC (LeanSAC's
    update with SB3's per-tensor Adam on flat buffers: SB3's learner bit for bit, 1.5 x its speed,
    ``docs/imitation.md``; the default since issue 19's session 19, before it ``"lean"``, whose fused
    Adam rounds otherwise and whose learners held in 1 of 4 seeds against SB3's 4 of 4), ``"sb3"``
    for GAIL-PPO; None for BC (imitation's). A run records its trainer, so the runs of the old
    default keep their identity (``--trainer lean``)."""
    if method != "gail":
        return None
    return "lean-sb3adam" if learner == "sac" else "sb3"


def learner_config(store: Store, matrix: Matrix, *, exp: str, method: str, learner: str, expert_buffer: int | None,
                   seed: int, profile: str, timesteps: int | None, rollout_run: int | None,
                   trainer: str | None = None):
    """(config, rollout run) of a GAIL or BC learner.

    ``trainer=None`` is the default (:func:`default_learner_trainer`). As an expert's, the trainer is
    recorded only when it is not SB3's own, so the SB3 learners recorded before the lean generator
    keep their identity (``--trainer sb3`` gives exactly their config).
    """
    e = matrix.experiment(exp)
    if method not in ("gail", "bc"):
        raise UserError(f"unknown method {method!r}; known: gail, bc")
    if learner not in ("sac", "ppo"):
        raise UserError(f"unknown learner {learner!r}; known: sac, ppo")
    if method == "bc" and trainer is not None:
        raise UserError("a trainer is for GAIL learners' generators; BC trains with imitation's BC")
    if method == "gail":
        trainer = trainer or default_learner_trainer(method, learner)
        if trainer not in LEARNER_TRAINERS["sac"]:
            raise UserError(f"unknown trainer {trainer!r}; known: {', '.join(LEARNER_TRAINERS['sac'])}")
        if trainer not in LEARNER_TRAINERS[learner]:
            raise UserError(f"the {trainer} trainer is for GAIL-SAC learners; GAIL-PPO trains with SB3's own PPO")
    if expert_buffer is not None and expert_buffer <= 0:
        raise UserError(f"the expert buffer must be > 0 transitions, got {expert_buffer}")
    p = matrix.profile(profile)
    if rollout_run is not None:
        ro = repo.get_run(store, rollout_run)
        if ro.kind != "rollout" or ro.status != "finished":
            raise UserError(f"run {rollout_run} is a {ro.status} {ro.kind} run, not a finished rollout")
    else:  # the newest rollouts of a SAC expert (controller rollouts only when named)
        ro = next((r for r in reversed(repo.list_runs(store, kind="rollout", experiment_key=e.key))
                   if r.status == "finished" and r.profile == profile and r.parent_run_id is not None), None)
        if ro is None:
            raise UserError(f"no expert rollouts of a {profile}-profile expert for experiment {e.key}: make them "
                            f"with `capctl train expert --exp {e.key} --profile {profile}` then "
                            f"`capctl rollout --exp {e.key}` (or name other rollouts by their run id)")
    expert = repo.get_run(store, ro.parent_run_id) if ro.parent_run_id is not None else None
    ro_spec = RolloutSpec.from_record(ro.config)
    if ro_spec.experiment != e.key:
        raise UserError(f"rollout run {ro.id} is of experiment {ro_spec.experiment}, not {e.key}")
    unrecorded: frozenset[str] = frozenset()
    if learner == "sac" and expert is not None and expert.algo == "sac":  # the expert's own, as it recorded it
        expert_spec = ExpertSpec.from_record(expert.config)
        algo, unrecorded = expert_spec.algo, expert_spec.unrecorded
    elif learner == "sac" and expert is not None:
        algo = matrix.algorithm("sac")
    else:
        algo = matrix.algorithm(learner)
    if expert is None:  # a controller's rollouts: the preset under this profile, as an expert would get it
        algo = replace(algo, **{k: getattr(p, k) for k in ("buffer_size", "learning_starts")
                                if getattr(p, k) is not None})
    if p.gamma is not None and (expert is None or learner != "sac" or expert.algo != "sac"):
        algo = replace(algo, gamma=p.gamma)  # a preset (not the expert's own config): the profile's discount
    steps = timesteps if timesteps is not None else p.budget(e.timesteps, e.key)
    if steps <= 0:
        raise UserError(f"timesteps must be > 0, got {steps}")
    selection = None
    if method == "gail" and p.learner_selection != "final":  # a BC learner has one policy to hand on
        selection = profile_selection(p, p.learner_selection)
    spec = LearnerSpec(method=method, learner=learner if method == "gail" else None, experiment=e.key,
                       rollout_run=ro.id, expert_run=expert.id if expert is not None else None,
                       expert_controller=ro_spec.controller, expert_buffer=expert_buffer, seed=seed,
                       profile=profile, total_timesteps=steps if method == "gail" else None, algo=algo,
                       imitation=matrix.imitation_for(profile), env=ro_spec.env,
                       checkpoint_every=min(p.checkpoint_every, steps), trainer=trainer or "sb3",
                       selection=selection, unrecorded=unrecorded)
    return spec.to_record(), ro


def learner_identity(store: Store, matrix: Matrix, **args: Any) -> tuple[str | None, int | None]:
    """``(config hash, stored id)`` of the learner :func:`imitate` trains for these
    :func:`learner_config` arguments (the queue's learner job): the hash None where they do not
    resolve (the rollouts are not finished), the id None where that learner is not stored."""
    try:
        cfg, _ = learner_config(store, matrix, **args)
    except UserError:
        return None, None
    return stored_identity(store, cfg, "learner")


@dataclass
class _LearnerRow:
    """A learner's run row, opened (created, or reopened to resume), and what its training reads."""

    run_id: int
    resumed: bool
    rec: RunRecorder
    rdir: Path
    spec: Any
    icfg: Any
    demos: Any


def _open_learner(store: Store, matrix: Matrix, cfg: dict[str, Any], ro, *, resume: bool | str,
                  force: bool) -> _LearnerRow | TrainOutcome:
    """The row of ``cfg`` (a :class:`TrainOutcome` instead when an identical run finished, unless ``force``)."""
    from capctl.agents.rollouts import load_transitions

    method, seed, profile = cfg["method"], cfg["seed"], cfg["profile"]
    e = matrix.experiment(cfg["experiment"])
    h = repo.config_hash(cfg)
    if not force and resume is not True:
        done = repo.find_run(store, h, "learner", ["finished"])
        if done is not None:
            return TrainOutcome(done.id, "already-finished", cfg["total_timesteps"] or 0)
    repo.mark_stale_runs(store)
    if resume == "auto":
        resume = repo.find_run(store, h, "learner", ["interrupted", "failed", "stale"]) is not None
    spec = env_spec_from_dict(cfg["env"], matrix.env.model_path.parent)
    icfg = LearnerSpec.from_record(cfg).imitation
    if repo.latest_artifact(store, ro.id, "rollouts") is None:  # imported from a bundle, which ships none
        restore_rollout_files(store, matrix, ro)
    demos = load_transitions(repo.verified_artifact_path(store, repo.latest_artifact(store, ro.id, "rollouts")),
                             cfg["expert_buffer"], seed)
    tag = f"{method}-{cfg['learner']}" if method == "gail" else "bc"
    if resume:
        prev = repo.find_run(store, h, "learner", ["interrupted", "failed", "stale"])
        if prev is None:
            raise UserError(f"nothing to resume: no interrupted {tag} learner of this config; train it afresh instead")
        run_id = prev.id
        repo.reopen_run(store, run_id)
    else:
        name = f"{e.label}__{tag}__buf{cfg['expert_buffer'] or 'all'}__seed{seed}__{profile}"
        run_id = start_run(store, e, name=name, kind="learner", config=cfg, seed=seed, algo=cfg["learner"] or "bc",
                           reward=spec.reward_name, profile=profile, total_timesteps=cfg["total_timesteps"],
                           parent_run_id=ro.id)
    rdir = run_dir(store, run_id, f"{e.label}-{tag}")
    return _LearnerRow(run_id, bool(resume), RunRecorder(store, run_id), rdir, spec, icfg, demos)


def imitate(store: Store, matrix: Matrix, *, exp: str, method: str = "gail", learner: str = "sac",
            expert_buffer: int | None = None, seed: int = 0, profile: str = "quick", timesteps: int | None = None,
            rollout_run: int | None = None, resume: bool | str = False, force: bool = False,
            progress: Progress | None = None, trainer: str | None = None) -> TrainOutcome:
    """Train a GAIL (SAC or PPO generator) or BC learner from an experiment's expert rollouts.

    ``trainer``: the GAIL-SAC generator's update, ``"lean-sb3adam"`` (the default: the lean update with
    SB3's per-tensor Adam, SB3's learner bit for bit), ``"lean"`` (fused Adam) or ``"sb3"``; ``"lockstep"``
    (fused Adam) and ``"lockstep-sb3adam"`` (SB3's Adam) train it as a lockstep group of one
    (:func:`imitate_lockstep`).
    """
    from capctl.agents.bc import save_bc_policy, train_bc

    cfg, ro = learner_config(store, matrix, exp=exp, method=method, learner=learner, expert_buffer=expert_buffer,
                             seed=seed, profile=profile, timesteps=timesteps, rollout_run=rollout_run, trainer=trainer)
    if cfg.get("trainer") in LOCKSTEP_GENERATOR:
        return imitate_lockstep(store, matrix, learners=[{"exp": exp, "seed": seed, "expert_buffer": expert_buffer,
                                                          "rollout_run": ro.id}], profile=profile,
                                timesteps=timesteps, resume=resume, force=force, progress=progress,
                                trainer=cfg["trainer"])[0]
    row = _open_learner(store, matrix, cfg, ro, resume=resume, force=force)
    if isinstance(row, TrainOutcome):
        return row
    rec, rdir, icfg = row.rec, row.rdir, row.icfg
    if method == "bc":
        with rec.recording(lambda: 0):
            policy = train_bc(row.spec, row.demos, icfg, seed=seed, log_dir=rdir / "log", on_epoch=rec.metrics)
            path = rdir / "policy.pt"
            save_bc_policy(policy, path)
            repo.add_artifact(store, row.run_id, "policy", path, step=icfg.bc_epochs)
        return TrainOutcome(row.run_id, "finished", 0)

    run = _gail_run(store, row, cfg)
    g, total, per_round = run.g, run.total, run.g.trainer.gen_train_timesteps
    t0 = time.perf_counter()
    with rec.recording(lambda: run.steps):
        while run.steps + per_round <= total:
            run.after_round(g.round(rec.metrics))
            if progress:
                progress(run.steps, total)
        run.finish()
    g.venv.close()
    dt = time.perf_counter() - t0
    return TrainOutcome(row.run_id, "finished", total, (run.steps - run.start) / dt if dt > 0 else None,
                        run.selected)


def imitate_lockstep(store: Store, matrix: Matrix, *, learners: list[dict[str, Any]], profile: str = "quick",
                     timesteps: int | None = None, resume: bool | str = False, force: bool = False,
                     progress: Progress | None = None, trainer: str = "lockstep") -> list[TrainOutcome]:
    """Train GAIL-SAC learners in one process, their generators in lockstep (``capctl.agents.gail_lockstep``).

    ``learners``: one dict per learner, ``{"exp", "seed", "expert_buffer" (None: all), "rollout_run"
    (None: the experiment's newest expert rollouts)}``. Each is recorded as :func:`imitate` records one
    (its row, curve, checkpoints with discriminator and replay buffer, final SAC zip), with
    ``trainer`` in its config. Learners that already finished are reported, not retrained.
    ``trainer``: ``"lockstep"`` (the generators' Adam fused, as ``lean``'s) or ``"lockstep-sb3adam"``
    (SB3's own per-tensor Adam, as ``lean-sb3adam``'s: the update of the campaign's learners, stacked).
    """
    if trainer not in LOCKSTEP_GENERATOR:
        raise UserError(f"unknown lockstep trainer {trainer!r}; known: {', '.join(LOCKSTEP_GENERATOR)}")
    from capctl.agents.gail_lockstep import LockstepGAIL
    from capctl.agents.lockstep import capture_rng

    cfgs = [learner_config(store, matrix, exp=x["exp"], method="gail", learner="sac",
                           expert_buffer=x.get("expert_buffer"), seed=x["seed"], profile=profile,
                           timesteps=timesteps, rollout_run=x.get("rollout_run"), trainer=trainer)
            for x in learners]
    hashes = [repo.config_hash(c) for c, _ in cfgs]
    if len(set(hashes)) != len(hashes):
        raise UserError("the same learner (experiment, seed, rollouts, expert buffer) is named twice")
    outcomes: dict[int, TrainOutcome] = {}
    groups: dict[str, list[tuple[int, _GailRun, Any]]] = {}  # runs that share networks and rounds
    for k, (cfg, ro) in enumerate(cfgs):
        row = _open_learner(store, matrix, cfg, ro, resume=resume, force=force)
        if isinstance(row, TrainOutcome):
            outcomes[k] = row
            continue
        run = _gail_run(store, row, cfg)
        rng = capture_rng()  # what this learner's single run would draw next (build and resume draw before)
        key = json.dumps([cfg["algo"], cfg["imitation"]["gen_train_timesteps"]], sort_keys=True)
        groups.setdefault(key, []).append((k, run, rng))
    grand = sum(run.total for members in groups.values() for _, run, _ in members)
    offset = 0
    for members in groups.values():
        runs = [run for _, run, _ in members]
        lock = LockstepGAIL([r.g for r in runs], [r.total for r in runs], [rng for _, _, rng in members])
        t0 = time.perf_counter()
        with contextlib.ExitStack() as stack:
            for r in runs:
                stack.enter_context(r.rec.recording(lambda r=r: r.steps, peers=len(runs)))
            lock.learn(on_episode=[r.rec.metrics for r in runs],
                       on_round=lambda i, step, stats, runs=runs: runs[i].after_round(stats),
                       on_progress=(lambda n, done=offset: progress(done + n, grand)) if progress else None)
            for r in runs:
                r.finish()
        dt = time.perf_counter() - t0
        rate = sum(r.steps - r.start for r in runs) / len(runs) / dt if dt > 0 else None
        for (k, r, _) in members:
            r.g.venv.close()
            outcomes[k] = TrainOutcome(r.run_id, "finished", r.total, rate, r.selected)
        offset += sum(r.total for r in runs)
    if progress:
        progress(grand, grand)
    return [outcomes[k] for k in range(len(cfgs))]
