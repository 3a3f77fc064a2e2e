"""Model selection: validation scores of an expert's or a learner's weights, their ranking, the
weights handed on, and the paper's metrics of every checkpoint as a learning curve."""

from __future__ import annotations

import shutil
from collections.abc import Container, Iterator
from pathlib import Path
from typing import Any

from capctl.config import VALIDATION_RANKS, Matrix, env_spec_from_dict
from capctl.errors import CapctlError, UserError
from capctl.evaluation.batch import EvaluationResult, evaluate_policy
from capctl.pipeline.runs import Progress, RunRecorder, warn
from capctl.pipeline.weights import _load_weights, model_candidates
from capctl.runs import Selection
from capctl.store import repo
from capctl.store.db import Store


def _validation_prefix(sel: dict[str, Any]) -> str:
    return f"val_{float(sel['horizon_s']):g}s/"


def profile_selection(profile, rule: str, *, every: int = 0) -> Selection:
    """The selection a run of ``profile`` records for ``rule`` (its ``model_selection`` or
    ``learner_selection``): the profile's validation states, seed and horizon, in one place for the
    experts, the learners and ``capctl runs select``."""
    return Selection(rule=rule, seed=profile.validation_seed, horizon_s=profile.validation_horizon_s, every=every,
                     states=profile.validation_states, rank=profile.validation_rank)


def rank_of(sel: dict[str, Any]) -> str:
    """The rank a recorded selection ranks its weights by (:class:`Selection`'s default where the
    record has none: every run before the field)."""
    return sel.get("rank", Selection.rank)


def validate(model, spec, sel: dict[str, Any]) -> dict[str, float]:
    """The paper's four metrics of ``model``'s deterministic policy from the validation states of
    ``sel`` (``sel["states"]`` states, else the experiment's ``eval_states``, drawn from ``sel["seed"]``,
    over ``sel["horizon_s"]``), as ``val_<H>s/<metric>`` curve entries. The training's random streams
    are not touched."""
    from capctl.agents import experts

    vspec = spec.with_overrides(eval_seed=int(sel["seed"]), eval_horizon_s=float(sel["horizon_s"]),
                                eval_states=int(sel.get("states") or spec.eval_states))
    res = evaluate_policy(vspec, experts.policy_function(model))
    return {_validation_prefix(sel) + k: float(v) for k, v in res.mean.items()}


def ranked(scores: dict[int, dict[str, float]], rank: str = "duty_cycle") -> list[int]:
    """Steps from best to worst. ``rank="duty_cycle"`` (a selection's ``rank``, the default): highest
    validation duty cycle, then lowest RMS error, then the later step; ``"rms_deg"``: lowest RMS error,
    then highest duty cycle, then the later step."""
    if rank == "duty_cycle":
        return sorted(scores, key=lambda k: (scores[k]["duty_cycle"], -scores[k]["rms_deg"], k), reverse=True)
    if rank == "rms_deg":
        return sorted(scores, key=lambda k: (-scores[k]["rms_deg"], scores[k]["duty_cycle"], k), reverse=True)
    raise ValueError(f"unknown validation rank {rank!r}; known: {', '.join(VALIDATION_RANKS)}")


def validation_scores(store: Store, run_id: int, sel: dict[str, Any]) -> dict[int, dict[str, float]]:
    """``{step: {metric: value}}`` of the validation entries recorded in a run's curve."""
    return _curve_points(store, run_id, _validation_prefix(sel))


def score_candidates(store: Store, run, spec, sel: dict[str, Any], rec: RunRecorder,
                     progress: Progress | None = None) -> dict[int, dict[str, float]]:
    """Validation scores of every weights a run has (:func:`model_candidates`): those its curve holds
    already, the others scored now (loaded sha256-verified, :func:`validate`) and recorded in its curve
    at their step, as an expert's checkpoints are scored while it trains. Weights that no longer
    verify are passed over, with a note. ``progress(k, n)`` after each."""
    scores = validation_scores(store, run.id, sel)
    todo = [(step, art) for step, art in sorted(model_candidates(store, run.id).items()) if step not in scores]
    for k, (step, art) in enumerate(todo):
        try:
            model = _load_weights(store, run, art)
        except CapctlError as exc:
            warn(f"run {run.id}: not scoring the weights at step {step}: {exc}")
            continue
        rec.metrics(step, validate(model, spec, sel))
        rec.flush()
        rec.heartbeat()  # a learner scores its ~24 weights in a minute or two: still alive
        if progress:
            progress(k + 1, len(todo))
    return validation_scores(store, run.id, sel)


def hand_on_best(store: Store, run_id: int, rdir: Path, sel: dict[str, Any], scores: dict[int, dict[str, float]],
                 *, final_step: int, rec: RunRecorder, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Make the best-scored weights that still verify (:func:`ranked`) the run's ``model`` artifact (a
    copy in ``rdir``; what evaluate, rollout and imitate load), the choice in its metadata (with
    ``meta``) and in the curve (``select/selected_step`` at ``final_step``); the choice."""
    cands = model_candidates(store, run_id)
    src = best = None
    for best in ranked({k: v for k, v in scores.items() if k in cands}, rank_of(sel)):
        try:
            src = repo.verified_artifact_path(store, cands[best])
        except CapctlError as exc:
            warn(f"run {run_id}: not selecting the model at step {best}: {exc}")
            continue
        break
    if src is None or best is None:
        raise CapctlError(f"run {run_id}: none of its weights verifies, so there is no model to hand on")
    chosen = rdir / "model.zip"
    shutil.copyfile(src, chosen)
    repo.add_artifact(store, run_id, "model", chosen, step=best,
                      meta={"selection": sel["rule"], "selected_step": best, "final_step": final_step,
                            "validation": scores[best], **(meta or {})})
    rec.metrics(final_step, {"select/selected_step": float(best)})
    rec.flush()
    return {"selected_step": best, "final_step": final_step, "validation": scores[best]}


def _curve_points(store: Store, run_id: int, prefix: str) -> dict[int, dict[str, float]]:
    """``{step: {metric: value}}`` of a run's curve entries named ``<prefix><metric>``."""
    out: dict[int, dict[str, float]] = {}
    for step, name, v in repo.metrics_of(store, run_id):
        if name.startswith(prefix):
            out.setdefault(int(step), {})[name[len(prefix):]] = v
    return out


def checkpoint_evaluations(store: Store, matrix: Matrix, *, run_id: int, horizon_s: float = 300.0,
                           skip: Container[int] = (), progress: Progress | None = None
                           ) -> Iterator[tuple[int, EvaluationResult]]:
    """``(step, result)`` for every verified checkpoint and the final weights of an expert run
    (:func:`model_candidates`, by step), each evaluated deterministically from the six states over
    ``horizon_s``; steps in ``skip`` are passed over. The run and horizon are checked here, before
    the first evaluation; nothing is written. ``progress(k, n)`` once the caller has taken each result."""
    from capctl.agents import experts

    run = repo.get_run(store, run_id)
    if run.kind != "expert":
        raise UserError(f"run {run_id} is a {run.kind} run; checkpoint curves are for expert runs")
    if not horizon_s > 0:
        raise UserError(f"the horizon must be > 0 s, got {horizon_s}")
    spec = env_spec_from_dict(run.config["env"], matrix.env.model_path.parent).with_overrides(
        eval_horizon_s=float(horizon_s))
    ckpts = [art for _, art in sorted(model_candidates(store, run_id).items())]

    def results() -> Iterator[tuple[int, EvaluationResult]]:
        for k, art in enumerate(ckpts):
            if art.step in skip:
                continue
            model = _load_weights(store, run, art)
            yield int(art.step), evaluate_policy(spec, experts.policy_function(model))
            if progress:  # once the caller has taken the result (checkpoint_curve: recorded it)
                progress(k + 1, len(ckpts))

    return results()


def checkpoint_curve(store: Store, matrix: Matrix, *, run_id: int, horizon_s: float = 300.0,
                     progress: Progress | None = None) -> dict[int, dict[str, float]]:
    """Evaluate every verified checkpoint of an expert run (deterministic, the six states, ``horizon_s``)
    and record the mean metrics in the run's curve as ``eval_<H>s/<metric>`` at the checkpoint's
    step: the paper's metrics as a learning curve. Checkpoints already recorded are not redone.
    Returns every recorded point, ``{step: {metric: value}}``."""
    prefix = f"eval_{horizon_s:g}s/"
    curve = _curve_points(store, run_id, prefix)
    for step, res in checkpoint_evaluations(store, matrix, run_id=run_id, horizon_s=horizon_s, skip=set(curve),
                                            progress=progress):
        mean = {name: float(v) for name, v in res.mean.items()}
        repo.add_metrics(store, run_id, [(step, prefix + name, v) for name, v in mean.items()])
        curve[step] = mean
    return curve
