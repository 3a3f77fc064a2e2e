"""Evaluation runs: a controller or a trained run from the six states, its per-state rows, trace and figure."""

from __future__ import annotations

from typing import Any

import numpy as np

from capctl.config import Matrix, env_spec_from_dict, env_spec_to_dict
from capctl.errors import UserError
from capctl.evaluation.batch import evaluate_policy, initial_errors_deg
from capctl.evaluation.runner import make_controller
from capctl.pipeline.runs import EvalOutcome, Progress, RunRecorder, run_dir, start_run, stored_identity
from capctl.pipeline.weights import _load_policy
from capctl.runs import EnvRecord, EvaluationSpec
from capctl.store import repo
from capctl.store.db import Store


def evaluation_config(exp_key: str, spec, *, controller: str | None = None, run_id: int | None = None,
                      step: int | None = None) -> dict[str, Any]:
    """The resolved config (the identity) of an evaluation of ``controller`` or of run ``run_id`` on ``spec``."""
    return EvaluationSpec(experiment=exp_key, controller=controller, policy_run=run_id,
                          env=EnvRecord.from_record(env_spec_to_dict(spec)), horizon_s=spec.eval_horizon_s,
                          policy_step=None if step is None else int(step)).to_record()


def _resolve(store: Store, matrix: Matrix, *, exp: str | None, controller: str | None, run_id: int | None,
             profile: str | None, horizon_s: float | None, step: int | None):
    """(experiment, env spec, label, the evaluated run or None, config) of an evaluation, checked."""
    if (run_id is None) == (controller is None):
        raise UserError("give a run id or a controller name (one of them)")
    if step is not None and run_id is None:
        raise UserError("a step needs a run id: it picks one of that run's checkpoints")
    src = None
    if run_id is not None:
        src = repo.get_run(store, run_id)
        if src.kind not in ("expert", "learner"):
            raise UserError(f"run {run_id} is a {src.kind} run; only expert and learner runs can be evaluated")
        if src.status != "finished" and step is None:  # a saved checkpoint is what it is, mid-run too
            raise UserError(f"run {run_id} is {src.status}, not finished: evaluate it once it finishes, "
                            "or one of its saved checkpoints now, by its step")
        e = matrix.experiment(src.experiment.key)
        spec = env_spec_from_dict(src.config["env"], matrix.env.model_path.parent)
        if profile is not None and matrix.profile(profile).eval_horizon_s is not None:
            spec = spec.with_overrides(eval_horizon_s=matrix.profile(profile).eval_horizon_s)
        label = f"run{run_id}" if step is None else f"run{run_id}at{step}"
    else:
        if exp is None:
            raise UserError("a controller is evaluated on an experiment: give one")
        e = matrix.experiment(exp)
        spec = matrix.env_spec(exp, profile=profile)
        label = controller
    if horizon_s is not None:
        if not (np.isfinite(horizon_s) and horizon_s > 0):
            raise UserError(f"the horizon must be a finite number of seconds > 0, got {horizon_s}")
        spec = spec.with_overrides(eval_horizon_s=float(horizon_s))
    return e, spec, label, src, evaluation_config(e.key, spec, controller=controller, run_id=run_id, step=step)


def stored_evaluation(store: Store, matrix: Matrix, *, exp: str | None = None, controller: str | None = None,
                      run_id: int | None = None, profile: str | None = None,
                      horizon_s: float | None = None) -> int | None:
    """The id of the finished evaluation :func:`evaluate` would find stored for these arguments (and
    return without evaluating), or None: none is stored, or the run is not finished yet."""
    return evaluation_identity(store, matrix, exp=exp, controller=controller, run_id=run_id, profile=profile,
                               horizon_s=horizon_s)[1]


def evaluation_identity(store: Store, matrix: Matrix, *, exp: str | None = None, controller: str | None = None,
                        run_id: int | None = None, profile: str | None = None,
                        horizon_s: float | None = None) -> tuple[str | None, int | None]:
    """``(config hash, stored id)`` of the evaluation :func:`evaluate` would make for these arguments:
    the hash None where they do not resolve yet (the run is not finished), the id None where that
    evaluation is not stored (:func:`stored_evaluation`)."""
    try:
        *_, cfg = _resolve(store, matrix, exp=exp, controller=controller, run_id=run_id, profile=profile,
                           horizon_s=horizon_s, step=None)
    except UserError:
        return None, None
    return stored_identity(store, cfg, "evaluation")


def evaluate(store: Store, matrix: Matrix, *, exp: str | None = None, controller: str | None = None,
             run_id: int | None = None, profile: str | None = None, horizon_s: float | None = None,
             force: bool = False, progress: Progress | None = None, step: int | None = None,
             figure: bool = True) -> EvalOutcome:
    """Evaluate a baseline controller (``exp`` + ``controller``) or a trained run (``run_id``).

    ``step``: evaluate the run's weights at that step (a checkpoint, or the final weights at the
    run's last step, :func:`model_candidates`) instead of the model it hands on; a checkpoint of a
    run still training (or interrupted) too. Such an evaluation
    records ``policy_step`` in its config; the reports never take it for the run's own.
    ``figure``: write the trace figure (capctl.report.traces.write_evaluation_figure) once it is stored."""
    e, spec, label, src, cfg = _resolve(store, matrix, exp=exp, controller=controller, run_id=run_id,
                                        profile=profile, horizon_s=horizon_s, step=step)
    h = repo.config_hash(cfg)
    if not force:
        done = repo.find_run(store, h, "evaluation", ["finished"])
        if done is not None:
            run = repo.get_run(store, done.id)
            rows = [_row_dict(r) for r in run.evaluations]
            trace = next((a for a in run.artifacts if a.kind == "trace"), None)
            return EvalOutcome(done.id, None, True, rows, store.results_dir / trace.path if trace else None,
                               label)
    if run_id is not None:
        policy = _load_policy(store, src, matrix.env.model_path.parent, step=step)
    else:
        policy = make_controller(spec, controller).act
    eval_id = start_run(store, e, name=f"{e.label}__eval__{label}", kind="evaluation", config=cfg,
                        parent_run_id=run_id, algo=controller or src.algo,
                        reward=spec.reward_name, profile=src.profile if run_id is not None else profile)
    done = {"steps": 0}
    with RunRecorder(store, eval_id, trains=False).recording(lambda: done["steps"]):  # finished, interrupted or failed
        res = evaluate_policy(spec, policy, progress=progress)
        init = initial_errors_deg(spec)
        rows = [{"state_index": i, "initial_error_deg": float(init[i]), **res.per_state[i],
                 "episode_return": float(res.returns[i]), "rate_limit_exceeded_s": res.rate_limit_exceeded_s[i]}
                for i in range(len(res.per_state))]
        repo.add_eval_results(store, eval_id, rows)
        d = run_dir(store, eval_id, f"{e.label}-eval-{label}")
        trace = d / "trace.npz"
        np.savez_compressed(trace, time_s=res.time_s, alpha_deg=res.alpha_deg.astype(np.float32))
        repo.add_artifact(store, eval_id, "trace", trace, meta={"wall_s": res.wall_s, "n_steps": res.n_steps})
        done["steps"] = res.n_steps
    if figure:  # every evaluation, queued or not, writes <results>/figures/<exp>_<what>_trace.{png,pdf}
        from capctl.report.traces import write_evaluation_figure

        write_evaluation_figure(store, eval_id)
    return EvalOutcome(eval_id, res, False, rows, trace, label)


def _row_dict(r) -> dict[str, Any]:
    return {k: getattr(r, k) for k in ("state_index", "initial_error_deg", "rms_deg", "duty_cycle", "max_deg",
                                       "min_deg", "episode_return", "rate_limit_exceeded_s")}
