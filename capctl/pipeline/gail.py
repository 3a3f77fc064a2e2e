"""A GAIL learner's rounds as a run: checkpoints (generator, discriminator, replay buffer) and
resuming from the newest one that verifies."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from capctl.errors import CapctlError, UserError
from capctl.pipeline.learner_weights import select_learner_model
from capctl.pipeline.runs import RunRecorder, warn
from capctl.runs import LOCKSTEP_GENERATOR, LearnerSpec
from capctl.store import repo
from capctl.store.db import Store

if TYPE_CHECKING:
    from capctl.pipeline.learners import _LearnerRow


@dataclass
class _GailRun:
    """A GAIL learner ready to play rounds: its row, its learner (resumed from its newest checkpoint)
    and what a round leaves in the database; shared by the single and the lockstep loops."""

    store: Store
    row: _LearnerRow
    cfg: dict[str, Any]
    g: Any  # capctl.agents.gail.GailLearner
    start: int

    def __post_init__(self) -> None:
        self.last_ckpt = self.start
        self.selected: dict[str, Any] | None = None  # set by finish() when the config has a selection

    @property
    def run_id(self) -> int:
        return self.row.run_id

    @property
    def rec(self) -> RunRecorder:
        return self.row.rec

    @property
    def total(self) -> int:
        return int(self.cfg["total_timesteps"])

    @property
    def steps(self) -> int:
        return int(self.g.gen.num_timesteps)

    def checkpoint(self, step: int) -> None:
        store, rdir, g = self.store, self.row.rdir, self.g
        self.rec.heartbeat(step)  # nothing is saved once another process holds the run (RunTakenOver)
        self.rec.clock(step)  # before the checkpoint's row: a resume from an older one cuts it back
        self.rec.flush()
        zp = rdir / f"checkpoint_{step:09d}.zip"
        g.gen.save(zp)
        repo.add_artifact(store, self.run_id, "checkpoint", zp, step=step)
        dp = rdir / f"discriminator_{step:09d}.pt"
        g.save_discriminator(dp)
        repo.add_artifact(store, self.run_id, "discriminator", dp, step=step)
        if self.cfg["learner"] == "sac":
            self.rec.replace_artifact("replay_buffer", rdir / f"replay_{step:09d}.pkl", g.save_replay_buffer, step)
        self.rec.heartbeat(step)

    def after_round(self, stats: dict[str, float]) -> None:
        """A round's discriminator stats into the curve, a heartbeat, a checkpoint when one is due."""
        n = self.steps
        self.rec.metrics(n, stats)
        self.rec.heartbeat(n)
        if n - self.last_ckpt >= self.cfg["checkpoint_every"]:
            self.checkpoint(n)
            self.last_ckpt = n

    def finish(self) -> None:
        """Save the final generator (inside the recorder's context). With a ``selection`` in the
        config (``learner_selection``), it is the ``final_model`` artifact, and the ``model`` artifact
        (what evaluate loads) is the checkpoint or final weights that score best from the validation
        states, as an expert's (:func:`capctl.pipeline.selection.hand_on_best`)."""
        sel = self.cfg.get("selection")
        if sel is None:
            final = self.row.rdir / "model.zip"
            self.g.gen.save(final)
            repo.add_artifact(self.store, self.run_id, "model", final, step=self.steps)
            return
        final = self.row.rdir / "model_final.zip"
        self.g.gen.save(final)
        repo.add_artifact(self.store, self.run_id, "final_model", final, step=self.steps)
        self.selected = select_learner_model(self.store, repo.get_run(self.store, self.run_id), self.row.rdir,
                                             self.row.spec, sel, self.rec)


def _gail_run(store: Store, row: _LearnerRow, cfg: dict[str, Any]) -> _GailRun:
    """Build the GAIL learner of ``cfg`` and, for a resumed row, load its newest checkpoint."""
    from capctl.agents.gail import build_gail

    total = cfg["total_timesteps"]
    lspec = LearnerSpec.from_record(cfg)
    algo_spec, trainer = lspec.algo, lspec.trainer
    g = build_gail(algo_spec, cfg["learner"], row.spec, row.demos, row.icfg, seed=cfg["seed"],
                   total_timesteps=total, log_dir=row.rdir / "log", buffer_size=algo_spec.buffer_size,
                   learning_starts=algo_spec.learning_starts, trainer=LOCKSTEP_GENERATOR.get(trainer, trainer))
    run_id = row.run_id
    if row.resumed:
        _resume_gail(store, run_id, g)
    per_round = g.trainer.gen_train_timesteps
    if total < per_round:
        raise UserError(f"a budget of {total} timesteps is less than one GAIL round ({per_round} generator steps)")
    return _GailRun(store, row, cfg, g, int(g.gen.num_timesteps))


def _resume_gail(store: Store, run_id: int, g) -> int:
    """Load a resumed learner's newest checkpoint that still verifies, with its discriminator (a kill
    between the two files leaves a checkpoint without one: the one before it is used); its step, or
    0 when none is usable (the learner starts afresh). As an expert's
    (:func:`capctl.pipeline.experts._resume_expert`): a checkpoint whose file is missing or changed
    is never loaded, capctl says so and falls back; the curve is cut back to the checkpoint used."""
    discs = {int(a.step): a for a in repo.artifacts_of(store, run_id, "discriminator")}
    rbs = {int(a.step): a for a in repo.artifacts_of(store, run_id, "replay_buffer") if a.step is not None}
    for ckpt in repo.artifacts_of(store, run_id, "checkpoint"):  # newest first
        step = int(ckpt.step)
        try:
            if step not in discs:
                raise CapctlError("its discriminator was not saved")
            gen_path = repo.verified_artifact_path(store, ckpt)
            disc_path = repo.verified_artifact_path(store, discs[step])
        except CapctlError as exc:
            warn(f"skipping checkpoint at step {step}: {exc}")
            continue
        g.load_generator(gen_path, step)
        g.load_discriminator(disc_path)
        try:
            if step not in rbs:
                raise CapctlError("its replay buffer was not kept")
            g.load_replay_buffer(repo.verified_artifact_path(store, rbs[step]))
        except CapctlError as exc:
            if hasattr(g.gen, "replay_buffer"):
                warn(f"checkpoint at step {step} resumes with an empty replay buffer: {exc}")
        repo.resume_from(store, run_id, step)
        return step
    warn(f"run {run_id}: no usable checkpoint, restarting from scratch")
    repo.resume_from(store, run_id, 0)
    return 0
