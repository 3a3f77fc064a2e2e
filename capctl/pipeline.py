"""spec -> run -> store: the one place that joins the agents and the results database."""

from __future__ import annotations

import shutil
import signal
import traceback
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capctl.config import Matrix, env_spec_from_dict, env_spec_to_dict
from capctl.errors import CapctlError, UserError
from capctl.evaluation.batch import EvaluationResult
from capctl.provenance import git_commit, package_versions
from capctl.store import repo
from capctl.store.db import Store

__all__ = ["TrainOutcome", "train_expert", "evaluate", "EvalOutcome"]

Progress = Callable[[int, int], None]


@dataclass
class TrainOutcome:
    run_id: int
    status: str  # "finished" | "already-finished"
    timesteps: int
    steps_per_s: float | None = None


@dataclass
class EvalOutcome:
    run_id: int
    result: EvaluationResult | None
    reused: bool
    per_state: list[dict[str, Any]]
    trace_path: Path | None


@contextmanager
def _sigterm_as_interrupt():
    """Let ``kill`` (SIGTERM) unwind like Ctrl-C, so the run is marked interrupted on the way out."""
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not in the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_dir(store: Store, run_id: int, name: str) -> Path:
    d = store.results_dir / "runs" / f"{run_id:05d}-{name}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def expert_config(matrix: Matrix, exp: str, algo: str, reward: str | None, seed: int, profile: str,
                  timesteps: int | None) -> dict[str, Any]:
    """The resolved config of an expert run: everything that decides its result."""
    e = matrix.experiment(exp)
    a = matrix.algorithm(algo)
    if a.kind == "ppo":
        raise UserError("ppo is a learner ablation (capctl imitate --learner ppo), not an expert algorithm")
    p = matrix.profile(profile)
    spec = matrix.env_spec(exp, reward=reward, profile=profile)
    steps = timesteps if timesteps is not None else p.budget(e.timesteps)
    if steps <= 0:
        raise UserError("--timesteps must be > 0")
    algo_d = asdict(a)
    algo_d["net_arch"] = list(a.net_arch)
    if p.buffer_size is not None:
        algo_d["buffer_size"] = p.buffer_size
    if p.learning_starts is not None:
        algo_d["learning_starts"] = p.learning_starts
    return {"kind": "expert", "experiment": e.key, "algo": algo_d, "reward": spec.reward_name,
            "env": env_spec_to_dict(spec), "total_timesteps": steps, "seed": seed, "profile": p.name,
            "checkpoint_every": min(p.checkpoint_every, steps)}


def _algo_from(cfg: dict[str, Any]):
    from capctl.config import AlgoSpec

    d = dict(cfg)
    d["net_arch"] = tuple(d["net_arch"])
    return AlgoSpec(**d)


def train_expert(store: Store, matrix: Matrix, *, exp: str, algo: str = "sac", reward: str | None = None,
                 seed: int = 0, profile: str = "quick", timesteps: int | None = None, resume: bool = False,
                 force: bool = False, progress: Progress | None = None) -> TrainOutcome:
    """Train (or resume) one expert; record the run, checkpoints, curve and final model."""
    cfg = expert_config(matrix, exp, algo, reward, seed, profile, timesteps)
    h = repo.config_hash(cfg)
    e = matrix.experiment(exp)
    total = cfg["total_timesteps"]
    if not force and not resume:
        done = repo.find_run(store, h, "expert", ["finished"])
        if done is not None:
            return TrainOutcome(done.id, "already-finished", total)
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    repo.mark_stale_runs(store)
    from capctl.agents import experts

    spec = env_spec_from_dict(cfg["env"], matrix.env.model_path.parent)
    algo_spec = _algo_from(cfg["algo"])
    env = experts.make_env(spec)
    if resume:
        prev = repo.find_run(store, h, "expert", ["interrupted", "failed", "stale"])
        if prev is None:
            raise UserError(f"nothing to resume: no interrupted run of this config ({e.label}, {algo}, seed {seed}, "
                            f"profile {profile}); run it without --resume")
        run_id = prev.id
        ckpt = repo.latest_artifact(store, run_id, "checkpoint")
        if ckpt is None:
            model = experts.build_model(algo_spec, env, seed, buffer_size=cfg["algo"]["buffer_size"],
                                        learning_starts=cfg["algo"]["learning_starts"])
            start = 0
        else:
            model = experts.load_model(algo_spec, repo.verified_artifact_path(store, ckpt), env=env)
            rb = next((a for a in repo.artifacts_of(store, run_id, "replay_buffer") if a.step == ckpt.step), None)
            if rb is not None:
                model.load_replay_buffer(repo.verified_artifact_path(store, rb))
            start = int(ckpt.step)
        repo.delete_metrics_after(store, run_id, start)
        repo.reopen_run(store, run_id)
    else:
        name = f"{e.label}__{algo}__{cfg['reward']}__seed{seed}__{profile}"
        run_id = repo.create_run(store, name=name, kind="expert", experiment_id=exp_id, config=cfg,
                                 versions=package_versions(), git_commit=git_commit(), seed=seed, algo=algo,
                                 reward=cfg["reward"], profile=profile, total_timesteps=total)
        model = experts.build_model(algo_spec, env, seed, buffer_size=cfg["algo"]["buffer_size"],
                                    learning_starts=cfg["algo"]["learning_starts"])
        start = 0
    rdir = run_dir(store, run_id, f"{e.label}-{algo}")
    buffer: list[tuple[int, str, float]] = []

    def flush() -> None:
        repo.add_metrics(store, run_id, buffer)
        buffer.clear()

    def on_episode(step: int, vals: dict[str, float]) -> None:
        buffer.extend((step, k, v) for k, v in vals.items())
        if len(buffer) > 200:
            flush()

    def on_checkpoint(model, step: int) -> None:
        flush()
        zp = rdir / f"checkpoint_{step:09d}.zip"
        model.save(zp)
        repo.add_artifact(store, run_id, "checkpoint", zp, step=step)
        if hasattr(model, "save_replay_buffer"):
            # keep only the newest replay buffer on disk: it is the big one
            for old in repo.artifacts_of(store, run_id, "replay_buffer"):
                (store.results_dir / old.path).unlink(missing_ok=True)
                repo.remove_artifact(store, old.id)
            rp = rdir / f"replay_{step:09d}.pkl"
            model.save_replay_buffer(rp)
            repo.add_artifact(store, run_id, "replay_buffer", rp, step=step)
        repo.heartbeat(store, run_id, step)

    hooks = experts.TrainHooks(
        on_progress=(lambda n: progress(n, total)) if progress else None,
        on_episode=on_episode, on_checkpoint=on_checkpoint,
        on_heartbeat=lambda n: repo.heartbeat(store, run_id, n),
        checkpoint_every=cfg["checkpoint_every"])
    import time

    t0 = time.perf_counter()
    try:
        with _sigterm_as_interrupt():
            experts.train(model, total, hooks)
            flush()
            final = rdir / "model.zip"
            model.save(final)
            repo.add_artifact(store, run_id, "model", final, step=int(model.num_timesteps))
    except KeyboardInterrupt:
        _safe_flush(flush)
        repo.end_run(store, run_id, "interrupted", "interrupted (Ctrl-C or SIGTERM)", int(model.num_timesteps))
        raise
    except BaseException as exc:
        _safe_flush(flush)
        repo.end_run(store, run_id, "failed", "".join(traceback.format_exception_only(exc)).strip(),
                     int(model.num_timesteps))
        raise
    finally:
        env.close()
    repo.finish_run(store, run_id, int(model.num_timesteps))
    if progress:
        progress(total, total)
    dt = time.perf_counter() - t0
    return TrainOutcome(run_id, "finished", total, (total - start) / dt if dt > 0 else None)


def _safe_flush(flush: Callable[[], None]) -> None:
    try:
        flush()
    except Exception:  # the database may be what failed; the run row still gets its status
        pass


# ------------------------------------------------------------------------------------ evaluation
def evaluate(store: Store, matrix: Matrix, *, exp: str | None = None, controller: str | None = None,
             run_id: int | None = None, profile: str | None = None, horizon_s: float | None = None,
             force: bool = False, progress: Progress | None = None) -> EvalOutcome:
    """Evaluate a baseline controller (``exp`` + ``controller``) or a trained run (``run_id``)."""
    from capctl.evaluation.batch import evaluate_policy, initial_errors_deg
    from capctl.evaluation.runner import make_controller

    if (run_id is None) == (controller is None):
        raise UserError("give either --run ID or --controller NAME")
    if run_id is not None:
        src = repo.get_run(store, run_id)
        if src.kind not in ("expert", "learner"):
            raise UserError(f"run {run_id} is a {src.kind} run; only expert and learner runs can be evaluated")
        if src.status != "finished":
            raise UserError(f"run {run_id} is {src.status}, not finished: resume it first")
        e = matrix.experiment(src.experiment.key)
        spec = env_spec_from_dict(src.config["env"], matrix.env.model_path.parent)
        if profile is not None and matrix.profile(profile).eval_horizon_s is not None:
            spec = spec.with_overrides(eval_horizon_s=matrix.profile(profile).eval_horizon_s)
        label = f"run{run_id}"
    else:
        if exp is None:
            raise UserError("--exp is required with --controller")
        e = matrix.experiment(exp)
        spec = matrix.env_spec(exp, profile=profile)
        label = controller
    if horizon_s is not None:
        spec = spec.with_overrides(eval_horizon_s=float(horizon_s))
    cfg = {"kind": "evaluation", "experiment": e.key, "controller": controller, "policy_run": run_id,
           "env": env_spec_to_dict(spec), "horizon_s": spec.eval_horizon_s, "deterministic": True}
    h = repo.config_hash(cfg)
    if not force:
        done = repo.find_run(store, h, "evaluation", ["finished"])
        if done is not None:
            run = repo.get_run(store, done.id)
            rows = [_row_dict(r) for r in run.evaluations]
            trace = next((a for a in run.artifacts if a.kind == "trace"), None)
            return EvalOutcome(done.id, None, True, rows, store.results_dir / trace.path if trace else None)
    if run_id is not None:
        model_art = repo.latest_artifact(store, run_id, "model")
        if model_art is None:
            raise CapctlError(f"run {run_id} has no recorded model artifact")
        from capctl.agents import experts

        model = experts.load_model(_algo_from(src.config["algo"]), repo.verified_artifact_path(store, model_art))
        policy = experts.policy_function(model)
    else:
        policy = make_controller(spec, controller).act
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    eval_id = repo.create_run(store, name=f"{e.label}__eval__{label}", kind="evaluation", experiment_id=exp_id,
                              config=cfg, versions=package_versions(), git_commit=git_commit(),
                              parent_run_id=run_id, algo=controller or src.algo,
                              reward=spec.reward_name, profile=profile)
    try:
        with _sigterm_as_interrupt():
            res = evaluate_policy(spec, policy, progress=progress)
    except KeyboardInterrupt:
        repo.end_run(store, eval_id, "interrupted", "interrupted")
        raise
    except BaseException as exc:
        repo.end_run(store, eval_id, "failed", "".join(traceback.format_exception_only(exc)).strip())
        raise
    init = initial_errors_deg(spec)
    rows = [{"state_index": i, "initial_error_deg": float(init[i]), **res.per_state[i],
             "episode_return": float(res.returns[i]), "rate_limit_exceeded_s": res.rate_limit_exceeded_s[i]}
            for i in range(len(res.per_state))]
    repo.add_eval_results(store, eval_id, rows)
    d = run_dir(store, eval_id, f"{e.label}-eval-{label}")
    trace = d / "trace.npz"
    np.savez_compressed(trace, time_s=res.time_s, alpha_deg=res.alpha_deg.astype(np.float32))
    repo.add_artifact(store, eval_id, "trace", trace, meta={"wall_s": res.wall_s, "n_steps": res.n_steps})
    repo.finish_run(store, eval_id, res.n_steps)
    return EvalOutcome(eval_id, res, False, rows, trace)


def _row_dict(r) -> dict[str, Any]:
    return {k: getattr(r, k) for k in ("state_index", "initial_error_deg", "rms_deg", "duty_cycle", "max_deg",
                                       "min_deg", "episode_return", "rate_limit_exceeded_s")}


def remove_run_files(store: Store, run_id: int, name: str) -> None:
    shutil.rmtree(run_dir(store, run_id, name), ignore_errors=True)
