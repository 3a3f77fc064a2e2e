"""Which weights a GAIL learner hands on (``learner_selection``, ``docs/choices.md``): its
checkpoints and final weights scored from the validation states when it finishes, and the same
choice made afterwards, without training again, for a learner trained before its profile selected
or under another selection (``capctl runs select``)."""

from __future__ import annotations

from typing import Any

from capctl.config import Matrix, env_spec_from_dict
from capctl.errors import CapctlError, UserError
from capctl.pipeline.runs import Progress, RunRecorder, TrainOutcome, run_dir, start_run, stored_identity
from capctl.pipeline.selection import hand_on_best, profile_selection, score_candidates
from capctl.provenance import git_commit
from capctl.runs import LearnerSpec
from capctl.store import repo
from capctl.store.db import Store

__all__ = ["check_selectable", "select_learner_model", "select_trained_learner"]


def select_learner_model(store: Store, run, rdir, spec, sel: dict[str, Any], rec: RunRecorder,
                         progress=None, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Score a learner's checkpoints and final weights from the validation states (each recorded in
    its curve, ``val_<H>s/*``) and hand on the best as its ``model``; the choice."""
    scores = score_candidates(store, run, spec, sel, rec, progress)
    final = repo.latest_artifact(store, run.id, "final_model")
    return hand_on_best(store, run.id, rdir, sel, scores, final_step=int(final.step), rec=rec, meta=meta)


def _selectable(store: Store, matrix: Matrix, run_id: int):
    """(source run, selection, config, checkpoints, final model) of :func:`select_trained_learner`,
    or the UserError that refuses it (nothing written)."""
    src = repo.get_run(store, run_id)  # a UserError where it is not stored
    if src.kind != "learner":
        what = f"an {src.kind}" if src.kind[0] in "ae" else f"a {src.kind}"
        raise UserError(f"run {run_id} is {what} run; `capctl runs select` takes a finished GAIL learner")
    if src.config.get("method") != "gail":
        raise UserError(f"run {run_id} is a BC learner: it has one policy, nothing to select from")
    if src.status != "finished":
        raise UserError(f"run {run_id} is {src.status}, not finished: resume it (`capctl runs resume {run_id}`)")
    p = matrix.profile(src.profile)
    if p.learner_selection == "final":
        raise UserError(f"profile {p.name}'s learners hand on their final weights (learner_selection = \"final\"): "
                        f"run {run_id} is already what it asks for")
    sel = profile_selection(p, p.learner_selection)
    old = src.config.get("selection")
    if old is not None and old == sel.to_record():
        raise UserError(f"run {run_id} selected its weights already, with its profile's selection "
                        f"({old['rule']}): nothing to select again")
    cfg = {**src.config, "selection": sel.to_record()}
    LearnerSpec.from_record(cfg)  # a config a learner could record
    ckpts = repo.artifacts_of(store, run_id, "checkpoint")
    # a learner that selected under another selection (validation states, rank) keeps its final weights apart
    final = repo.latest_artifact(store, run_id, "model" if old is None else "final_model")
    if not ckpts or final is None:
        raise UserError(f"run {run_id} has no checkpoints to select from (a results bundle ships none): train the "
                        f"learner again with its profile's selection (`capctl imitate --exp {src.config['experiment']} "
                        f"--profile {src.profile}`, or queue it)")
    bad = []
    for a in [*ckpts, final]:
        try:
            repo.verified_artifact_path(store, a)
        except CapctlError as exc:
            bad.append(f"step {a.step}: {exc}")
    if bad:
        raise UserError(f"run {run_id}'s weights are not all here, so its selection cannot be the one its training "
                        f"would make: {'; '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}; train the learner again "
                        f"(`capctl imitate --exp {src.config['experiment']} --profile {src.profile}`)")
    return src, sel, cfg, ckpts, final


def select_trained_learner(store: Store, matrix: Matrix, run_id: int, progress: Progress | None = None
                           ) -> TrainOutcome:
    """The learner that ``learner_selection`` asks for, made from a finished GAIL learner of the same
    config that hands on its final weights (trained before its profile selected), or that selected
    under another selection (the profile's validation states or rank changed since), without training
    it again: a run of its own (the config plus its ``selection``, a new identity) whose checkpoints and
    final weights are the source run's files (sha256-verified), scored from the validation states and
    the best handed on, exactly as a run trained with the selection does when it finishes (the
    selection changes no update). It records the source's package versions and git commit (theirs
    made the weights) and its curve less the clock (no second training to time); the ``model``
    artifact's metadata names the source run and this code's commit. Refused, with nothing
    written, where any of the source's checkpoints is gone or changed (a bundle ships none): the
    learner is then trained again (``capctl imitate``)."""
    src, sel, cfg, ckpts, final = _selectable(store, matrix, run_id)
    done = stored_identity(store, cfg, "learner")[1]
    if done is not None:
        return TrainOutcome(done, "already-finished", src.timesteps_done or 0)
    e = matrix.experiment(src.config["experiment"])
    new = start_run(store, e, name=src.name, kind="learner", config=cfg, seed=src.seed, algo=src.algo,
                    reward=src.reward, profile=src.profile, total_timesteps=src.total_timesteps,
                    parent_run_id=src.parent_run_id, provenance=(src.versions, src.git_commit))
    rec = RunRecorder(store, new, trains=False)
    steps = int(src.timesteps_done or 0)
    with rec.recording(lambda: steps):
        # the curve less the clock, and less the source's own scores and choice where it selected
        # (made under another selection: they would pass for this one's where the horizon is the same)
        drop = ("clock/",) if src.config.get("selection") is None else ("clock/", "val_", "select/")
        repo.add_metrics(store, new, [m for m in repo.metrics_of(store, run_id) if not m[1].startswith(drop)])
        for a in sorted(ckpts, key=lambda a: a.step):
            repo.add_artifact(store, new, "checkpoint", store.results_dir / a.path, step=a.step)
        repo.add_artifact(store, new, "final_model", store.results_dir / final.path, step=final.step)
        rdir = run_dir(store, new, f"{e.label}-gail-{src.config['learner']}")
        spec = env_spec_from_dict(cfg["env"], matrix.env.model_path.parent)
        chosen = select_learner_model(store, repo.get_run(store, new), rdir, spec, sel.to_record(), rec, progress,
                                      meta={"selected_from_run": run_id, "selected_with_commit": git_commit()})
    return TrainOutcome(new, "finished", steps, None, chosen)


def check_selectable(store: Store, matrix: Matrix, run_id: int) -> None:
    """Refuse (a UserError) what :func:`select_trained_learner` would refuse, before any work."""
    _selectable(store, matrix, run_id)
