"""Expert runs: their config (the identity), training one or several in lockstep, resuming, and
handing on the selected model."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from capctl.config import Matrix, env_spec_from_dict, env_spec_to_dict
from capctl.errors import CapctlError, UserError
from capctl.pipeline.runs import (
    Progress,
    RunRecorder,
    TrainOutcome,
    _drop_artifacts_after,
    run_dir,
    start_run,
    warn,
)
from capctl.pipeline.selection import hand_on_best, profile_selection, rank_of, ranked, validate, validation_scores
from capctl.pipeline.weights import model_candidates
from capctl.runs import EnvRecord, ExpertSpec
from capctl.store import repo
from capctl.store.db import Store


def expert_config(matrix: Matrix, exp: str, algo: str, reward: str | None, seed: int, profile: str,
                  timesteps: int | None, trainer: str | None = None) -> dict[str, Any]:
    """The resolved config of an expert run: everything that decides its result.

    ``trainer=None`` is the default trainer of the algorithm (:func:`default_trainer`): LeanSAC for
    SAC, LeanDDPG (SB3's DDPG bit for bit, less overhead) for DDPG.
    """
    e = matrix.experiment(exp)
    a = matrix.algorithm(algo)
    if a.kind == "ppo":
        raise UserError("ppo is a learner ablation (`capctl imitate --learner ppo`), not an expert algorithm")
    p = matrix.profile(profile)
    spec = matrix.env_spec(exp, reward=reward, profile=profile)
    steps = timesteps if timesteps is not None else p.budget(e.timesteps, e.key)
    if steps <= 0:
        raise UserError(f"timesteps must be > 0, got {steps}")
    if not 0 <= seed < 2**32:  # numpy's and torch's seeding range, checked before any row is written
        raise UserError(f"the seed must be in [0, 2**32), got {seed}")
    algo = replace(a, **{k: getattr(p, k) for k in ("buffer_size", "learning_starts", "gamma")
                         if getattr(p, k) is not None})  # the profile's overrides of the preset
    selection = None
    if p.model_selection != "final":
        selection = profile_selection(p, p.model_selection, every=p.validation_every)
    if trainer is None:
        trainer = default_trainer(a.kind)
    if trainer not in ("sb3", "lean", "lockstep"):
        raise UserError(f"unknown trainer {trainer!r}; known: sb3, lean, lockstep")
    if trainer == "lockstep" and a.kind != "sac":
        raise UserError(f"the lockstep trainer is for SAC experts; {a.kind.upper()} trains alone: lean (the "
                        f"default) or sb3")
    return ExpertSpec(experiment=e.key, algo=algo, reward=spec.reward_name,
                      env=EnvRecord.from_record(env_spec_to_dict(spec)), total_timesteps=steps, seed=seed,
                      profile=p.name, checkpoint_every=min(p.checkpoint_every, steps), selection=selection,
                      trainer=trainer).to_record()


def default_trainer(algo_kind: str) -> str:
    """The trainer of an expert run that names none: ``"lean"``. For SAC that is LeanSAC (SB3's SAC
    update with less overhead, tested equal to it: ``docs/lockstep.md``); for DDPG, since session 20,
    LeanDDPG (SB3's DDPG bit for bit: ``capctl.agents.lean_ddpg``). A DDPG run of SB3's own update
    (the default before) records no trainer and keeps its identity (``--trainer sb3``)."""
    return "lean"


def _resume_expert(store: Store, run_id: int, algo_spec, env, progress_note: Callable[[str], None],
                   trainer: str = "sb3"):
    """The newest checkpoint that still verifies (model + its replay buffer), else (None, 0).

    A checkpoint whose file is missing or changed is never loaded: capctl says so and falls back to
    the previous one, or to a fresh start; the curve is cut back to the checkpoint used.
    """
    from capctl.agents import experts

    for ckpt in repo.artifacts_of(store, run_id, "checkpoint"):  # newest first
        try:
            path = repo.verified_artifact_path(store, ckpt)
        except CapctlError as exc:
            progress_note(f"skipping checkpoint at step {ckpt.step}: {exc}")
            continue
        model = experts.load_model(algo_spec, path, env=env, trainer=trainer)
        rb = next((a for a in repo.artifacts_of(store, run_id, "replay_buffer") if a.step == ckpt.step), None)
        try:
            if rb is None:
                raise CapctlError("its replay buffer was not kept")
            model.load_replay_buffer(repo.verified_artifact_path(store, rb))
        except CapctlError as exc:
            progress_note(f"checkpoint at step {ckpt.step} resumes with an empty replay buffer: {exc}")
        return model, int(ckpt.step)
    progress_note(f"run {run_id}: no usable checkpoint, restarting from scratch")
    return None, 0


@dataclass
class _ExpertRun:
    """An expert run made ready to train: its row, model, env and hooks (see :func:`_prepare_expert`)."""

    run_id: int
    cfg: dict[str, Any]
    model: Any
    env: Any
    start: int
    rec: RunRecorder
    hooks: Any
    rdir: Path
    spec: Any = None
    selected: dict[str, Any] | None = None  # set by finish() when the config has a selection

    @property
    def total(self) -> int:
        return int(self.cfg["total_timesteps"])

    def finish(self) -> None:
        """Save the final model (inside the recorder's context, so a failure here marks the run).

        With a ``selection`` in the config, the final weights become the ``final_model`` artifact and
        the ``model`` artifact (what evaluate, rollout and imitate load) is the selected one."""
        store, step = self.rec.store, int(self.model.num_timesteps)
        self.rec.flush()
        sel = self.cfg.get("selection")
        if sel is None:
            final = self.rdir / "model.zip"
            self.model.save(final)
            repo.add_artifact(store, self.run_id, "model", final, step=step)
            return
        final = self.rdir / "model_final.zip"
        self.model.save(final)
        repo.add_artifact(store, self.run_id, "final_model", final, step=step)
        scores = validation_scores(store, self.run_id, sel)
        if step not in scores:
            self.rec.metrics(step, validate(self.model, self.spec, sel))
            self.rec.flush()
            scores = validation_scores(store, self.run_id, sel)
        self.selected = hand_on_best(store, self.run_id, self.rdir, sel, scores, final_step=step, rec=self.rec)


def _prepare_expert(store: Store, matrix: Matrix, cfg: dict[str, Any], *, resume: bool | str, force: bool,
                    progress: Progress | None, on_built: Callable[[], None] | None = None
                    ) -> _ExpertRun | TrainOutcome:
    """Create (or reopen, to resume) the run row of ``cfg`` and build its model and hooks.

    Returns a :class:`TrainOutcome` instead when an identical run already finished (and not ``force``).
    ``on_built`` is called right after a fresh model is built (the lockstep trainer captures the
    random streams a single run would go on with).
    """
    from capctl.agents import experts

    h = repo.config_hash(cfg)
    exp, algo, seed, profile = cfg["experiment"], cfg["algo"]["name"], cfg["seed"], cfg["profile"]
    e = matrix.experiment(exp)
    total = cfg["total_timesteps"]
    trainer = cfg.get("trainer", "sb3")
    model_trainer = "lean" if trainer == "lockstep" else trainer
    if not force and resume is not True:
        done = repo.find_run(store, h, "expert", ["finished"])
        if done is not None:
            return TrainOutcome(done.id, "already-finished", total)
    repo.mark_stale_runs(store)
    if resume == "auto":  # the queue: resume an interrupted run of this config if there is one
        resume = repo.find_run(store, h, "expert", ["interrupted", "failed", "stale"]) is not None
    spec = env_spec_from_dict(cfg["env"], matrix.env.model_path.parent)
    algo_spec = ExpertSpec.from_record(cfg).algo
    env = experts.make_env(spec)

    def build():
        model = experts.build_model(algo_spec, env, seed, buffer_size=algo_spec.buffer_size,
                                    learning_starts=algo_spec.learning_starts, trainer=model_trainer)
        if on_built is not None:
            on_built()
        return model

    if resume:
        prev = repo.find_run(store, h, "expert", ["interrupted", "failed", "stale"])
        if prev is None:
            raise UserError(f"nothing to resume: no interrupted run of this config ({e.label}, {algo}, seed {seed}, "
                            f"profile {profile}); train it afresh instead")
        run_id = prev.id
        model, start = _resume_expert(store, run_id, algo_spec, env, progress_note=warn, trainer=model_trainer)
        if model is None:
            model = build()
        repo.resume_from(store, run_id, start)
        _drop_artifacts_after(store, run_id, "validation_best", start)  # their scores went with the metrics
        repo.reopen_run(store, run_id)
    else:
        name = f"{e.label}__{algo}__{cfg['reward']}__seed{seed}__{profile}"
        run_id = start_run(store, e, name=name, kind="expert", config=cfg, seed=seed, algo=algo,
                           reward=cfg["reward"], profile=profile, total_timesteps=total)
        model = build()
        start = 0
    rdir = run_dir(store, run_id, f"{e.label}-{algo}")
    rec = RunRecorder(store, run_id)
    sel = cfg.get("selection")
    if start and sel is not None and start not in validation_scores(store, run_id, sel):
        # the checkpoint resumed from lost its score (the process died between saving it and
        # recording the score): score it now, or the selection could never hand it on
        rec.metrics(start, validate(model, spec, sel))
        rec.flush()

    def on_checkpoint(model, step: int) -> None:
        rec.heartbeat(step)  # nothing is saved once another process holds the run (RunTakenOver)
        rec.clock(step)  # before the checkpoint's row: a resume from an older one cuts it back
        rec.flush()
        zp = rdir / f"checkpoint_{step:09d}.zip"
        model.save(zp)
        repo.add_artifact(store, run_id, "checkpoint", zp, step=step)
        if hasattr(model, "save_replay_buffer"):
            rec.replace_artifact("replay_buffer", rdir / f"replay_{step:09d}.pkl", model.save_replay_buffer, step)
        if sel is not None:
            rec.metrics(step, validate(model, spec, sel))
            rec.flush()  # the checkpoint and its score land together
        rec.heartbeat(step)

    def on_validate(model, step: int) -> None:
        """Score the policy between checkpoints; keep its weights only while they are the best so far."""
        rec.heartbeat(step)
        rec.metrics(step, validate(model, spec, sel))
        rec.flush()
        scores, cands = validation_scores(store, run_id, sel), model_candidates(store, run_id)
        if ranked({k: v for k, v in scores.items() if k in cands or k == step}, rank_of(sel))[0] == step:
            rec.replace_artifact("validation_best", rdir / f"model_val_{step:09d}.zip", model.save, step)
        rec.heartbeat(step)

    every = int((sel or {}).get("every", 0))
    hooks = experts.TrainHooks(
        on_progress=(lambda n: progress(n, total)) if progress else None,
        on_episode=rec.metrics, on_checkpoint=on_checkpoint,
        on_heartbeat=rec.heartbeat,
        on_validate=on_validate if every else None,
        checkpoint_every=cfg["checkpoint_every"], validate_every=every)
    return _ExpertRun(run_id, cfg, model, env, start, rec, hooks, rdir, spec)


def train_expert(store: Store, matrix: Matrix, *, exp: str, algo: str = "sac", reward: str | None = None,
                 seed: int = 0, profile: str = "quick", timesteps: int | None = None, resume: bool | str = False,
                 force: bool = False, progress: Progress | None = None, trainer: str | None = None
                 ) -> TrainOutcome:
    """Train (or resume) one expert; record the run, checkpoints, curve and final model.

    ``resume=True`` continues the newest interrupted run of this config (an error if there is none);
    ``resume="auto"`` does so when there is one and starts afresh otherwise. ``trainer="lockstep"``
    trains it as a lockstep group of one (:func:`train_experts_lockstep`): the run its identity names.
    """
    from capctl.agents import experts

    cfg = expert_config(matrix, exp, algo, reward, seed, profile, timesteps, trainer)
    if cfg.get("trainer") == "lockstep":
        return train_experts_lockstep(store, matrix, pairs=[(exp, seed)], algo=algo, reward=reward, profile=profile,
                                      timesteps=timesteps, resume=resume, force=force, progress=progress)[0]
    run = _prepare_expert(store, matrix, cfg, resume=resume, force=force, progress=progress)
    if isinstance(run, TrainOutcome):
        return run
    t0 = time.perf_counter()
    with run.rec.recording(lambda: int(run.model.num_timesteps)):
        experts.train(run.model, run.total, run.hooks)
        run.finish()
    run.env.close()
    if progress:
        progress(run.total, run.total)
    dt = time.perf_counter() - t0
    return TrainOutcome(run.run_id, "finished", run.total, (run.total - run.start) / dt if dt > 0 else None,
                        run.selected)


def train_experts_lockstep(store: Store, matrix: Matrix, *, pairs: list[tuple[str, int]], algo: str = "sac",
                           reward: str | None = None, profile: str = "quick", timesteps: int | None = None,
                           resume: bool | str = False, force: bool = False,
                           progress: Progress | None = None) -> list[TrainOutcome]:
    """Train the experts ``pairs`` = [(experiment, seed), ...] in one process, in lockstep
    (``capctl.agents.lockstep``).

    Each run is recorded exactly as :func:`train_expert` records one (its own row, curve,
    checkpoints with replay buffers, final SB3 model, status on the way out), with
    ``"trainer": "lockstep"`` in its config. Runs that already finished are reported, not retrained.
    """
    from capctl.agents.lockstep import LockstepSAC, capture_rng

    cfgs = [expert_config(matrix, e, algo, reward, s, profile, timesteps, "lockstep") for e, s in pairs]
    outcomes: dict[int, TrainOutcome] = {}
    runs: list[_ExpertRun] = []
    slots: list[int] = []  # which of ``pairs`` each of ``runs`` is
    rngs: list = []
    for k, cfg in enumerate(cfgs):
        fresh: list = []
        r = _prepare_expert(store, matrix, cfg, resume=resume, force=force, progress=None,
                            on_built=lambda fresh=fresh: fresh.append(capture_rng()))
        if isinstance(r, TrainOutcome):
            outcomes[k] = r
            continue
        runs.append(r)
        slots.append(k)
        rngs.append(fresh[0] if fresh else None)  # None (resumed): LockstepSAC derives them
    if runs:
        grand = sum(r.total for r in runs)
        lock = LockstepSAC([r.model for r in runs], [r.total for r in runs], rngs, [r.hooks for r in runs])
        t0 = time.perf_counter()
        with contextlib.ExitStack() as stack:
            for r in runs:
                stack.enter_context(r.rec.recording(lambda r=r: int(r.model.num_timesteps), peers=len(runs)))
            lock.learn(on_progress=(lambda n: progress(n, grand)) if progress else None)
            for r in runs:
                r.finish()
        dt = time.perf_counter() - t0
        if progress:
            progress(grand, grand)
        rate = sum(r.total - r.start for r in runs) / len(runs) / dt if dt > 0 else None
        for k, r in zip(slots, runs):
            r.env.close()
            outcomes[k] = TrainOutcome(r.run_id, "finished", r.total, rate, r.selected)
    return [outcomes[k] for k in range(len(cfgs))]
