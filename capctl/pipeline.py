"""spec -> run -> store: the one place that joins the agents and the results database."""

from __future__ import annotations

import shutil
import signal
import traceback
from collections.abc import Callable, Container, Iterator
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
    selected: dict[str, Any] | None = None  # model_selection: the model artifact's meta


@dataclass
class EvalOutcome:
    run_id: int
    result: EvaluationResult | None
    reused: bool
    per_state: list[dict[str, Any]]
    trace_path: Path | None
    label: str  # what was evaluated: ``run7``, ``run7at300000`` (``step``) or the controller's name


@contextmanager
def sigterm_as_interrupt():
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
                  timesteps: int | None, trainer: str | None = None) -> dict[str, Any]:
    """The resolved config of an expert run: everything that decides its result.

    ``trainer=None`` is the default trainer of the algorithm (:func:`default_trainer`): LeanSAC for
    SAC, SB3's own update for DDPG.
    """
    e = matrix.experiment(exp)
    a = matrix.algorithm(algo)
    if a.kind == "ppo":
        raise UserError("ppo is a learner ablation (capctl imitate --learner ppo), not an expert algorithm")
    p = matrix.profile(profile)
    spec = matrix.env_spec(exp, reward=reward, profile=profile)
    steps = timesteps if timesteps is not None else p.budget(e.timesteps)
    if steps <= 0:
        raise UserError("--timesteps must be > 0")
    if not 0 <= seed < 2**32:  # numpy's and torch's seeding range, checked before any row is written
        raise UserError(f"--seed must be in [0, 2**32), got {seed}")
    algo_d = asdict(a)
    algo_d["net_arch"] = list(a.net_arch)
    if p.buffer_size is not None:
        algo_d["buffer_size"] = p.buffer_size
    if p.learning_starts is not None:
        algo_d["learning_starts"] = p.learning_starts
    if p.gamma is not None:
        algo_d["gamma"] = p.gamma
    cfg = {"kind": "expert", "experiment": e.key, "algo": algo_d, "reward": spec.reward_name,
            "env": env_spec_to_dict(spec), "total_timesteps": steps, "seed": seed, "profile": p.name,
            "checkpoint_every": min(p.checkpoint_every, steps)}
    if p.model_selection != "final":  # recorded only when set, so runs of the final model keep their identity
        cfg["selection"] = {"rule": p.model_selection, "seed": p.validation_seed,
                            "horizon_s": p.validation_horizon_s}
        if p.validation_every:  # recorded only when set, so runs validated at checkpoints keep their identity
            cfg["selection"]["every"] = p.validation_every
    if trainer is None:
        trainer = default_trainer(a.kind)
    if trainer not in ("sb3", "lean", "lockstep"):
        raise UserError(f"unknown trainer {trainer!r}; known: sb3, lean, lockstep")
    if trainer != "sb3":  # recorded only when not SB3's own, so SB3 runs keep their identity
        if a.kind != "sac":
            raise UserError(f"the {trainer} trainer is for SAC experts; DDPG trains with SB3's own update")
        cfg["trainer"] = trainer
    return cfg


def default_trainer(algo_kind: str) -> str:
    """The trainer of an expert run that names none: ``"lean"`` (LeanSAC, SB3's SAC update with less
    overhead, tested equal to it: ``docs/lockstep.md``) for SAC; ``"sb3"`` for the others."""
    return "lean" if algo_kind == "sac" else "sb3"


def _imitation_from(cfg: dict[str, Any]):
    """The ImitationSpec a learner run recorded (JSON lists back to tuples)."""
    from capctl.config import ImitationSpec

    return ImitationSpec(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items()})


def _algo_from(cfg: dict[str, Any]):
    from capctl.config import AlgoSpec

    d = dict(cfg)
    d["net_arch"] = tuple(d["net_arch"])
    return AlgoSpec(**d)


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


def warn(msg: str) -> None:
    """A note for the user on stderr (the pipeline's only output of its own)."""
    import sys

    print(f"capctl: {msg}", file=sys.stderr)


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
        cands = model_candidates(store, self.run_id)
        for best in ranked({k: v for k, v in scores.items() if k in cands}):
            try:
                src = repo.verified_artifact_path(store, cands[best])
            except CapctlError as exc:
                warn(f"run {self.run_id}: not selecting the model at step {best}: {exc}")
                continue
            break
        chosen = self.rdir / "model.zip"
        shutil.copyfile(src, chosen)
        repo.add_artifact(store, self.run_id, "model", chosen, step=best,
                          meta={"selection": sel["rule"], "selected_step": best, "final_step": step,
                                "validation": scores[best]})
        self.rec.metrics(step, {"select/selected_step": float(best)})
        self.rec.flush()
        self.selected = {"selected_step": best, "final_step": step, "validation": scores[best]}


def _validation_prefix(sel: dict[str, Any]) -> str:
    return f"val_{float(sel['horizon_s']):g}s/"


def validate(model, spec, sel: dict[str, Any]) -> dict[str, float]:
    """The paper's four metrics of ``model``'s deterministic policy from the validation states of
    ``sel`` (``eval_states`` states drawn from ``sel["seed"]``, over ``sel["horizon_s"]``), as
    ``val_<H>s/<metric>`` curve entries. The training's random streams are not touched."""
    from capctl.agents import experts
    from capctl.evaluation.batch import evaluate_policy

    vspec = spec.with_overrides(eval_seed=int(sel["seed"]), eval_horizon_s=float(sel["horizon_s"]))
    res = evaluate_policy(vspec, experts.policy_function(model))
    return {_validation_prefix(sel) + k: float(v) for k, v in res.mean.items()}


def ranked(scores: dict[int, dict[str, float]]) -> list[int]:
    """Steps from best to worst: highest validation duty cycle, then lowest RMS error, then latest."""
    return sorted(scores, key=lambda k: (scores[k]["duty_cycle"], -scores[k]["rms_deg"], k), reverse=True)


def validation_scores(store: Store, run_id: int, sel: dict[str, Any]) -> dict[int, dict[str, float]]:
    """``{step: {metric: value}}`` of the validation entries recorded in a run's curve."""
    return _curve_points(store, run_id, _validation_prefix(sel))


def _curve_points(store: Store, run_id: int, prefix: str) -> dict[int, dict[str, float]]:
    """``{step: {metric: value}}`` of a run's curve entries named ``<prefix><metric>``."""
    out: dict[int, dict[str, float]] = {}
    for step, name, v in repo.metrics_of(store, run_id):
        if name.startswith(prefix):
            out.setdefault(int(step), {})[name[len(prefix):]] = v
    return out


def model_candidates(store: Store, run_id: int) -> dict[int, Any]:
    """An expert run's weights by step: its checkpoints, the best weights validated between them
    (``validation_best``, with ``validation_every``), and its final model in place of the checkpoint
    one update before it at the same step (``final_model`` when the run selects one)."""
    cands = {int(c.step): c for c in repo.artifacts_of(store, run_id, "checkpoint")}
    for c in repo.artifacts_of(store, run_id, "validation_best"):
        cands.setdefault(int(c.step), c)
    final = repo.latest_artifact(store, run_id, "final_model") or repo.latest_artifact(store, run_id, "model")
    if final is not None:
        cands[int(final.step)] = final
    return cands


def _drop_artifacts_after(store: Store, run_id: int, kind: str, step: int) -> None:
    """Remove a run's ``kind`` artifacts (rows and files) recorded after ``step`` (a resume's start)."""
    _remove_artifacts(store, [a for a in repo.artifacts_of(store, run_id, kind)
                              if a.step is not None and int(a.step) > step])


def _remove_artifacts(store: Store, arts) -> None:
    """Delete these artifacts' files (or folders) under the results directory, and their rows."""
    for a in arts:
        p = store.results_dir / a.path
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        repo.remove_artifact(store, a.id)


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
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    repo.mark_stale_runs(store)
    if resume == "auto":  # the queue: resume an interrupted run of this config if there is one
        resume = repo.find_run(store, h, "expert", ["interrupted", "failed", "stale"]) is not None
    spec = env_spec_from_dict(cfg["env"], matrix.env.model_path.parent)
    algo_spec = _algo_from(cfg["algo"])
    env = experts.make_env(spec)

    def build():
        model = experts.build_model(algo_spec, env, seed, buffer_size=cfg["algo"]["buffer_size"],
                                    learning_starts=cfg["algo"]["learning_starts"], trainer=model_trainer)
        if on_built is not None:
            on_built()
        return model

    if resume:
        prev = repo.find_run(store, h, "expert", ["interrupted", "failed", "stale"])
        if prev is None:
            raise UserError(f"nothing to resume: no interrupted run of this config ({e.label}, {algo}, seed {seed}, "
                            f"profile {profile}); run it without --resume")
        run_id = prev.id
        model, start = _resume_expert(store, run_id, algo_spec, env, progress_note=warn, trainer=model_trainer)
        if model is None:
            model = build()
        repo.delete_metrics_after(store, run_id, start)
        _drop_artifacts_after(store, run_id, "validation_best", start)  # their scores went with the metrics
        repo.reopen_run(store, run_id)
    else:
        name = f"{e.label}__{algo}__{cfg['reward']}__seed{seed}__{profile}"
        run_id = repo.create_run(store, name=name, kind="expert", experiment_id=exp_id, config=cfg,
                                 versions=package_versions(), git_commit=git_commit(), seed=seed, algo=algo,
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
        rec.flush()
        zp = rdir / f"checkpoint_{step:09d}.zip"
        model.save(zp)
        repo.add_artifact(store, run_id, "checkpoint", zp, step=step)
        if hasattr(model, "save_replay_buffer"):
            rec.replace_artifact("replay_buffer", rdir / f"replay_{step:09d}.pkl", model.save_replay_buffer, step)
        if sel is not None:
            rec.metrics(step, validate(model, spec, sel))
            rec.flush()  # the checkpoint and its score land together
        repo.heartbeat(store, run_id, step)

    def on_validate(model, step: int) -> None:
        """Score the policy between checkpoints; keep its weights only while they are the best so far."""
        rec.metrics(step, validate(model, spec, sel))
        rec.flush()
        scores, cands = validation_scores(store, run_id, sel), model_candidates(store, run_id)
        if ranked({k: v for k, v in scores.items() if k in cands or k == step})[0] == step:
            rec.replace_artifact("validation_best", rdir / f"model_val_{step:09d}.zip", model.save, step)
        repo.heartbeat(store, run_id, step)

    every = int((sel or {}).get("every", 0))
    hooks = experts.TrainHooks(
        on_progress=(lambda n: progress(n, total)) if progress else None,
        on_episode=rec.metrics, on_checkpoint=on_checkpoint,
        on_heartbeat=lambda n: repo.heartbeat(store, run_id, n),
        on_validate=on_validate if every else None,
        checkpoint_every=cfg["checkpoint_every"], validate_every=every)
    return _ExpertRun(run_id, cfg, model, env, start, rec, hooks, rdir, spec)


def train_expert(store: Store, matrix: Matrix, *, exp: str, algo: str = "sac", reward: str | None = None,
                 seed: int = 0, profile: str = "quick", timesteps: int | None = None, resume: bool | str = False,
                 force: bool = False, progress: Progress | None = None, trainer: str | None = None
                 ) -> TrainOutcome:
    """Train (or resume) one expert; record the run, checkpoints, curve and final model.

    ``resume=True`` continues the newest interrupted run of this config (an error if there is none);
    ``resume="auto"`` does so when there is one and starts afresh otherwise.
    """
    from capctl.agents import experts

    cfg = expert_config(matrix, exp, algo, reward, seed, profile, timesteps, trainer)
    run = _prepare_expert(store, matrix, cfg, resume=resume, force=force, progress=progress)
    if isinstance(run, TrainOutcome):
        return run
    import time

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
    import contextlib
    import time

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
                stack.enter_context(r.rec.recording(lambda r=r: int(r.model.num_timesteps)))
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


class RunRecorder:
    """Buffered learning-curve writes, heartbeats, and the run's status on the way out."""

    def __init__(self, store: Store, run_id: int) -> None:
        self.store, self.run_id = store, run_id
        self._buf: list[tuple[int, str, float]] = []

    def metrics(self, step: int, vals: dict[str, float]) -> None:
        self._buf.extend((step, k, v) for k, v in vals.items())
        if len(self._buf) > 200:
            self.flush()

    def flush(self) -> None:
        repo.add_metrics(self.store, self.run_id, self._buf)
        self._buf.clear()

    def replace_artifact(self, kind: str, path: Path, save: Callable[[Path], None], step: int) -> None:
        """Write a new artifact of this kind and drop the older ones (the big replay buffers)."""
        _remove_artifacts(self.store, repo.artifacts_of(self.store, self.run_id, kind))
        save(path)
        repo.add_artifact(self.store, self.run_id, kind, path, step=step)

    @contextmanager
    def recording(self, steps_done: Callable[[], int]):
        """Run the body; mark the run finished, interrupted (Ctrl-C, SIGTERM) or failed."""
        try:
            with sigterm_as_interrupt():
                yield self
        except KeyboardInterrupt:
            _safe_flush(self.flush)
            repo.end_run(self.store, self.run_id, "interrupted", "interrupted (Ctrl-C or SIGTERM)", steps_done())
            raise
        except BaseException as exc:
            _safe_flush(self.flush)
            repo.end_run(self.store, self.run_id, "failed", "".join(traceback.format_exception_only(exc)).strip(),
                         steps_done())
            raise
        self.flush()
        repo.finish_run(self.store, self.run_id, steps_done())


def _safe_flush(flush: Callable[[], None]) -> None:
    try:
        flush()
    except Exception:  # the database may be what failed; the run row still gets its status
        pass


# ------------------------------------------------------------------------------------ evaluation
def evaluation_config(exp_key: str, spec, *, controller: str | None = None, run_id: int | None = None,
                      step: int | None = None) -> dict[str, Any]:
    """The resolved config (the identity) of an evaluation of ``controller`` or of run ``run_id`` on ``spec``."""
    cfg = {"kind": "evaluation", "experiment": exp_key, "controller": controller, "policy_run": run_id,
           "env": env_spec_to_dict(spec), "horizon_s": spec.eval_horizon_s, "deterministic": True}
    if step is not None:  # recorded only when given, so evaluations of the handed-on model keep their identity
        cfg["policy_step"] = int(step)
    return cfg


def evaluate(store: Store, matrix: Matrix, *, exp: str | None = None, controller: str | None = None,
             run_id: int | None = None, profile: str | None = None, horizon_s: float | None = None,
             force: bool = False, progress: Progress | None = None, step: int | None = None,
             figure: bool = True) -> EvalOutcome:
    """Evaluate a baseline controller (``exp`` + ``controller``) or a trained run (``run_id``).

    ``step``: evaluate the run's weights at that step (a checkpoint, or the final weights at the
    run's last step, :func:`model_candidates`) instead of the model it hands on. Such an evaluation
    records ``policy_step`` in its config; the reports never take it for the run's own.
    ``figure``: write the trace figure (capctl.report.plots.write_evaluation_figure) once it is stored."""
    from capctl.evaluation.batch import evaluate_policy, initial_errors_deg
    from capctl.evaluation.runner import make_controller

    if (run_id is None) == (controller is None):
        raise UserError("give either --run ID or --controller NAME")
    if step is not None and run_id is None:
        raise UserError("--step needs --run ID: it picks one of that run's checkpoints")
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
        label = f"run{run_id}" if step is None else f"run{run_id}at{step}"
    else:
        if exp is None:
            raise UserError("--exp is required with --controller")
        e = matrix.experiment(exp)
        spec = matrix.env_spec(exp, profile=profile)
        label = controller
    if horizon_s is not None:
        if not (np.isfinite(horizon_s) and horizon_s > 0):
            raise UserError(f"--horizon must be a finite number of seconds > 0, got {horizon_s}")
        spec = spec.with_overrides(eval_horizon_s=float(horizon_s))
    cfg = evaluation_config(e.key, spec, controller=controller, run_id=run_id, step=step)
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
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    eval_id = repo.create_run(store, name=f"{e.label}__eval__{label}", kind="evaluation", experiment_id=exp_id,
                              config=cfg, versions=package_versions(), git_commit=git_commit(),
                              parent_run_id=run_id, algo=controller or src.algo,
                              reward=spec.reward_name, profile=src.profile if run_id is not None else profile)
    try:
        with sigterm_as_interrupt():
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
    if figure:  # every evaluation, queued or not, writes <results>/figures/<exp>_<what>_trace.{png,pdf}
        from capctl.report.plots import write_evaluation_figure

        write_evaluation_figure(store, eval_id)
    return EvalOutcome(eval_id, res, False, rows, trace, label)


def _row_dict(r) -> dict[str, Any]:
    return {k: getattr(r, k) for k in ("state_index", "initial_error_deg", "rms_deg", "duty_cycle", "max_deg",
                                       "min_deg", "episode_return", "rate_limit_exceeded_s")}




# ------------------------------------------------------------------------------------ rollouts
def _latest_finished(store: Store, kind: str, exp_key: str, **where: Any):
    runs = [r for r in repo.list_runs(store, kind=kind, experiment_key=exp_key) if r.status == "finished"
            and all(getattr(r, k) == v for k, v in where.items())]
    return runs[-1] if runs else None


def _weights_at(store: Store, run, step: int):
    """The artifact holding a run's weights at ``step`` (:func:`model_candidates`), or a UserError
    that lists the steps it has."""
    if run.config.get("method") == "bc":
        raise UserError(f"run {run.id} is a BC learner: it has one policy and no checkpoints; "
                        "evaluate it without --step")
    cands = model_candidates(store, run.id)
    if step not in cands:
        raise UserError(f"run {run.id} has no weights at step {step}; it has: "
                        f"{', '.join(str(k) for k in sorted(cands)) or 'none'}")
    return cands[step]


def _load_policy(store: Store, run, model_dir: Path | None = None, checkpoint: int | None = None,
                 step: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """The batched deterministic policy of a finished expert or learner run (sha256-verified); with
    ``checkpoint``, that of its checkpoint at that step; with ``step``, its weights at that step
    (a checkpoint, or the final weights at the last step: :func:`model_candidates`)."""
    from capctl.agents import experts

    if step is not None:
        art = _weights_at(store, run, step)
    elif run.config.get("method") == "bc":
        from capctl.agents import imitate

        art = repo.latest_artifact(store, run.id, "policy")
        if art is None:
            raise CapctlError(f"run {run.id} has no recorded policy artifact")
        icfg = _imitation_from(run.config["imitation"])
        spec = env_spec_from_dict(run.config["env"], model_dir)
        policy = imitate.load_bc_policy(spec, icfg, repo.verified_artifact_path(store, art))

        class _Wrap:  # policy_function wants an algorithm with .policy
            pass

        w = _Wrap()
        w.policy = policy
        return experts.policy_function(w)  # type: ignore[arg-type]
    elif checkpoint is not None:
        ckpts = {int(c.step): c for c in repo.artifacts_of(store, run.id, "checkpoint")}
        if checkpoint not in ckpts:
            raise UserError(f"run {run.id} has no checkpoint at step {checkpoint}; it has: "
                            f"{', '.join(str(k) for k in sorted(ckpts)) or 'none'}")
        art = ckpts[checkpoint]
    else:
        art = repo.latest_artifact(store, run.id, "model")
    if art is None:
        raise CapctlError(f"run {run.id} has no recorded model artifact")
    return experts.policy_function(_load_weights(store, run, art))


def _load_weights(store: Store, run, art):
    """The model in an expert's or learner's weights artifact (sha256-verified): an SB3 zip, or the
    weights-only file a results bundle ships instead (:mod:`capctl.agents.slim`)."""
    from capctl.agents import experts

    path, algo = repo.verified_artifact_path(store, art), _algo_from(run.config["algo"])
    if (art.meta or {}).get("format") is not None:
        from capctl.agents import slim

        if art.meta["format"] != slim.FORMAT:
            raise CapctlError(f"artifact {art.id} ({art.path}) is in an unknown format {art.meta['format']!r}")
        return slim.load_model(algo, path)
    return experts.load_model(algo, path)


def checkpoint_evaluations(store: Store, matrix: Matrix, *, run_id: int, horizon_s: float = 300.0,
                           skip: Container[int] = (), progress: Progress | None = None
                           ) -> Iterator[tuple[int, EvaluationResult]]:
    """``(step, result)`` for every verified checkpoint and the final weights of an expert run
    (:func:`model_candidates`, by step), each evaluated deterministically from the six states over
    ``horizon_s``; steps in ``skip`` are passed over. The run and horizon are checked here, before
    the first evaluation; nothing is written. ``progress(k, n)`` once the caller has taken each result."""
    from capctl.agents import experts
    from capctl.evaluation.batch import evaluate_policy

    run = repo.get_run(store, run_id)
    if run.kind != "expert":
        raise UserError(f"run {run_id} is a {run.kind} run; checkpoint curves are for expert runs")
    if not horizon_s > 0:
        raise UserError("--horizon must be > 0")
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
    if run_id is not None:
        expert = repo.get_run(store, run_id)
        if expert.kind != "expert" or expert.status != "finished":
            raise UserError(f"run {run_id} is a {expert.status} {expert.kind} run, not a finished expert")
        if expert.experiment.key != e.key:
            raise UserError(f"run {run_id} is an expert of experiment {expert.experiment.key}, not {e.key}")
    else:
        expert = _latest_finished(store, "expert", e.key, algo="sac", reward="refined")
        if expert is None:
            raise UserError(f"no finished SAC expert for experiment {e.key}: train one with "
                            f"`capctl train expert --exp {e.key}`")
    if episodes is None and timesteps is None:
        episodes = matrix.imitation_for(expert.profile or "quick").rollout_episodes
    if (episodes is not None and episodes <= 0) or (timesteps is not None and timesteps <= 0):
        raise UserError("--episodes and --timesteps must be > 0")
    cfg = rollout_config(e.key, expert.id, expert.config["env"], episodes=episodes, timesteps=timesteps, seed=seed,
                         checkpoint=checkpoint)
    stored = None if force else _stored_rollout(store, cfg)
    if stored is not None:
        return stored
    spec = env_spec_from_dict(expert.config["env"], matrix.env.model_path.parent)
    policy = _load_policy(store, expert, matrix.env.model_path.parent, checkpoint)
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    at = f"at{checkpoint}" if checkpoint is not None else ""
    rid = repo.create_run(store, name=f"{e.label}__rollout__expert{expert.id}{at}__seed{seed}", kind="rollout",
                          experiment_id=exp_id, config=cfg, versions=package_versions(), git_commit=git_commit(),
                          seed=seed, algo=expert.algo, reward=expert.reward, profile=expert.profile,
                          parent_run_id=expert.id)
    return rid, _record_rollout(store, rid, e, policy, spec, seed, episodes, timesteps), False


def rollout_config(exp_key: str, expert_run: int, env: dict[str, Any], *, episodes: int | None,
                   timesteps: int | None, seed: int, checkpoint: int | None = None) -> dict[str, Any]:
    """The resolved config (the identity) of a rollout of expert run ``expert_run``."""
    cfg = {"kind": "rollout", "experiment": exp_key, "expert_run": expert_run, "episodes": episodes,
           "timesteps": timesteps, "seed": seed, "deterministic": True, "env": env}
    if checkpoint is not None:  # recorded only when given, so rollouts of the model keep their identity
        cfg["expert_step"] = int(checkpoint)
    return cfg


def _stored_rollout(store: Store, cfg: dict[str, Any]) -> tuple[int, dict[str, Any], bool] | None:
    """(run id, stats, True) of a finished rollout of exactly ``cfg`` that kept its artifact, else None."""
    done = repo.find_run(store, repo.config_hash(cfg), "rollout", ["finished"])
    art = repo.latest_artifact(store, done.id, "rollouts") if done is not None else None
    return (done.id, dict(art.meta or {}), True) if art is not None else None


def _controller_rollout(store: Store, matrix: Matrix, e, controller: str, profile: str, episodes: int | None,
                        timesteps: int | None, seed: int, force: bool) -> tuple[int, dict[str, Any], bool]:
    from capctl.evaluation.runner import make_controller

    spec = matrix.env_spec(e.key, profile=profile)
    ctrl = make_controller(spec, controller)  # unknown names: a UserError listing the known ones
    if episodes is None and timesteps is None:
        episodes = matrix.imitation_for(profile).rollout_episodes
    if (episodes is not None and episodes <= 0) or (timesteps is not None and timesteps <= 0):
        raise UserError("--episodes and --timesteps must be > 0")
    cfg = {"kind": "rollout", "experiment": e.key, "expert_run": None, "controller": controller,
           "episodes": episodes, "timesteps": timesteps, "seed": seed, "deterministic": True,
           "env": env_spec_to_dict(spec)}
    stored = None if force else _stored_rollout(store, cfg)
    if stored is not None:
        return stored
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    rid = repo.create_run(store, name=f"{e.label}__rollout__{controller}__seed{seed}", kind="rollout",
                          experiment_id=exp_id, config=cfg, versions=package_versions(), git_commit=git_commit(),
                          seed=seed, algo=controller, reward=spec.reward_name, profile=profile)
    return rid, _record_rollout(store, rid, e, ctrl.act, spec, seed, episodes, timesteps), False


def _record_rollout(store: Store, rid: int, e, policy, spec, seed: int, episodes: int | None,
                    timesteps: int | None) -> dict[str, Any]:
    from capctl.agents import imitate

    rec = RunRecorder(store, rid)
    with rec.recording(lambda: 0):
        trajs, stats = imitate.generate_rollouts(policy, spec, seed=seed, episodes=episodes, timesteps=timesteps)
        path = run_dir(store, rid, f"{e.label}-rollout") / "trajectories"
        imitate.save_rollouts(trajs, path)
        meta = asdict(stats)
        repo.add_artifact(store, rid, "rollouts", path, meta=meta)
        rec.metrics(0, {f"rollout/{k}": float(v) for k, v in meta.items()})
        repo.heartbeat(store, rid, stats.transitions)
    repo.end_run(store, rid, "finished", timesteps_done=stats.transitions)
    return meta


# ------------------------------------------------------------------------------------ learners
LEARNER_TRAINERS = {"sac": ("lean", "sb3", "lockstep"), "ppo": ("sb3",)}


def default_learner_trainer(method: str, learner: str) -> str | None:
    """The generator's trainer of a learner that names none: ``"lean"`` for GAIL-SAC (LeanSAC's update,
    tested equal to SB3's: ``docs/imitation.md``), ``"sb3"`` for GAIL-PPO; None for BC (imitation's)."""
    if method != "gail":
        return None
    return "lean" if learner == "sac" else "sb3"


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
        raise UserError("--trainer is for GAIL learners' generators; BC trains with imitation's BC")
    if method == "gail":
        trainer = trainer or default_learner_trainer(method, learner)
        if trainer not in ("sb3", "lean", "lockstep"):
            raise UserError(f"unknown trainer {trainer!r}; known: sb3, lean, lockstep")
        if trainer not in LEARNER_TRAINERS[learner]:
            raise UserError(f"the {trainer} trainer is for GAIL-SAC learners; GAIL-PPO trains with SB3's own PPO")
    if expert_buffer is not None and expert_buffer <= 0:
        raise UserError("--expert-buffer must be > 0")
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
                            f"`capctl rollout --exp {e.key}` (or name other rollouts with --rollout ID)")
    expert = repo.get_run(store, ro.parent_run_id) if ro.parent_run_id is not None else None
    if ro.config.get("experiment") != e.key:
        raise UserError(f"rollout run {ro.id} is of experiment {ro.config.get('experiment')}, not {e.key}")
    algo_d = dict(expert.config["algo"]) if learner == "sac" and expert is not None else {
        **asdict(matrix.algorithm(learner)), "net_arch": list(matrix.algorithm(learner).net_arch)}
    if learner == "sac" and expert is not None and expert.algo != "sac":
        algo_d = {**asdict(matrix.algorithm("sac")), "net_arch": list(matrix.algorithm("sac").net_arch)}
    if expert is None:  # a controller's rollouts: the preset under this profile, as an expert would get it
        for k in ("buffer_size", "learning_starts"):
            if getattr(p, k) is not None and k in algo_d:
                algo_d[k] = getattr(p, k)
    if p.gamma is not None and (expert is None or learner != "sac" or expert.algo != "sac"):
        algo_d["gamma"] = p.gamma  # a preset (not the expert's own config): the profile's discount
    steps = timesteps if timesteps is not None else p.budget(e.timesteps)
    if steps <= 0:
        raise UserError("--timesteps must be > 0")
    im = matrix.imitation_for(profile)
    cfg = {"kind": "learner", "method": method, "learner": learner if method == "gail" else None,
           "experiment": e.key, "rollout_run": ro.id, "expert_run": expert.id if expert is not None else None,
           "expert_controller": ro.config.get("controller"), "expert_buffer": expert_buffer,
           "seed": seed, "profile": profile, "total_timesteps": steps if method == "gail" else None,
           "algo": algo_d, "imitation": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(im).items()},
           "env": ro.config["env"], "checkpoint_every": min(p.checkpoint_every, steps)}
    if cfg["expert_controller"] is None:  # learners of SAC experts keep the identity they had before
        del cfg["expert_controller"]
    if trainer is not None and trainer != "sb3":  # recorded only when not SB3's own: SB3 learners keep their identity
        cfg["trainer"] = trainer
    return cfg, ro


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
    from capctl.agents import imitate as im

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
    icfg = _imitation_from(cfg["imitation"])
    demos = im.load_transitions(repo.verified_artifact_path(store, repo.latest_artifact(store, ro.id, "rollouts")),
                                cfg["expert_buffer"], seed)
    tag = f"{method}-{cfg['learner']}" if method == "gail" else "bc"
    if resume:
        prev = repo.find_run(store, h, "learner", ["interrupted", "failed", "stale"])
        if prev is None:
            raise UserError(f"nothing to resume: no interrupted {tag} learner of this config; run it without --resume")
        run_id = prev.id
        repo.reopen_run(store, run_id)
    else:
        exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
        name = f"{e.label}__{tag}__buf{cfg['expert_buffer'] or 'all'}__seed{seed}__{profile}"
        run_id = repo.create_run(store, name=name, kind="learner", experiment_id=exp_id, config=cfg,
                                 versions=package_versions(), git_commit=git_commit(), seed=seed,
                                 algo=cfg["learner"] or "bc", reward=spec.reward_name, profile=profile,
                                 total_timesteps=cfg["total_timesteps"], parent_run_id=ro.id)
    rdir = run_dir(store, run_id, f"{e.label}-{tag}")
    return _LearnerRow(run_id, bool(resume), RunRecorder(store, run_id), rdir, spec, icfg, demos)


@dataclass
class _GailRun:
    """A GAIL learner ready to play rounds: its row, its learner (resumed from its newest checkpoint)
    and what a round leaves in the database; shared by the single and the lockstep loops."""

    store: Store
    row: _LearnerRow
    cfg: dict[str, Any]
    g: Any  # capctl.agents.imitate.GailLearner
    start: int

    def __post_init__(self) -> None:
        self.last_ckpt = self.start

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
        import torch

        store, rdir, g = self.store, self.row.rdir, self.g
        self.rec.flush()
        zp = rdir / f"checkpoint_{step:09d}.zip"
        g.gen.save(zp)
        repo.add_artifact(store, self.run_id, "checkpoint", zp, step=step)
        dp = rdir / f"discriminator_{step:09d}.pt"
        torch.save({"reward_net": g.trainer._reward_net.state_dict(), "disc_opt": g.trainer._disc_opt.state_dict()},
                   dp)
        repo.add_artifact(store, self.run_id, "discriminator", dp, step=step)
        if self.cfg["learner"] == "sac":
            from stable_baselines3.common.save_util import save_to_pkl

            self.rec.replace_artifact("replay_buffer", rdir / f"replay_{step:09d}.pkl",
                                      lambda p: save_to_pkl(p, g.gen.replay_buffer.replay_buffer), step)
        repo.heartbeat(store, self.run_id, step)

    def after_round(self, stats: dict[str, float]) -> None:
        """A round's discriminator stats into the curve, a heartbeat, a checkpoint when one is due."""
        n = self.steps
        self.rec.metrics(n, stats)
        repo.heartbeat(self.store, self.run_id, n)
        if n - self.last_ckpt >= self.cfg["checkpoint_every"]:
            self.checkpoint(n)
            self.last_ckpt = n

    def finish(self) -> None:
        final = self.row.rdir / "model.zip"
        self.g.gen.save(final)
        repo.add_artifact(self.store, self.run_id, "model", final, step=self.steps)


def _gail_run(store: Store, row: _LearnerRow, cfg: dict[str, Any]) -> _GailRun:
    """Build the GAIL learner of ``cfg`` and, for a resumed row, load its newest checkpoint."""
    from capctl.agents import imitate as im

    total = cfg["total_timesteps"]
    algo_spec = _algo_from(cfg["algo"])
    trainer = cfg.get("trainer", "sb3")
    g = im.build_gail(algo_spec, cfg["learner"], row.spec, row.demos, row.icfg, seed=cfg["seed"],
                      total_timesteps=total, log_dir=row.rdir / "log", buffer_size=algo_spec.buffer_size,
                      learning_starts=algo_spec.learning_starts, trainer="lean" if trainer == "lockstep" else trainer)
    run_id = row.run_id
    if row.resumed:
        _resume_gail(store, run_id, g)
    per_round = g.trainer.gen_train_timesteps
    if total < per_round:
        raise UserError(f"--timesteps {total} is less than one GAIL round ({per_round} generator steps)")
    return _GailRun(store, row, cfg, g, int(g.gen.num_timesteps))


def _resume_gail(store: Store, run_id: int, g) -> int:
    """Load a resumed learner's newest checkpoint that still verifies, with its discriminator (a kill
    between the two files leaves a checkpoint without one: the one before it is used); its step, or
    0 when none is usable (the learner starts afresh). As :func:`_resume_expert`: a checkpoint whose
    file is missing or changed is never loaded, capctl says so and falls back; the curve is cut back
    to the checkpoint used."""
    import torch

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
        g.gen.set_parameters(str(gen_path), exact_match=True, device="cpu")
        g.gen.num_timesteps = step
        state = torch.load(disc_path, weights_only=True)
        g.trainer._reward_net.load_state_dict(state["reward_net"])
        g.trainer._disc_opt.load_state_dict(state["disc_opt"])
        try:
            if step not in rbs:
                raise CapctlError("its replay buffer was not kept")
            from stable_baselines3.common.save_util import load_from_pkl

            g.gen.replay_buffer.replay_buffer = load_from_pkl(repo.verified_artifact_path(store, rbs[step]))
        except CapctlError as exc:
            if hasattr(g.gen, "replay_buffer"):
                warn(f"checkpoint at step {step} resumes with an empty replay buffer: {exc}")
        repo.delete_metrics_after(store, run_id, step)
        return step
    warn(f"run {run_id}: no usable checkpoint, restarting from scratch")
    repo.delete_metrics_after(store, run_id, 0)
    return 0


def imitate(store: Store, matrix: Matrix, *, exp: str, method: str = "gail", learner: str = "sac",
            expert_buffer: int | None = None, seed: int = 0, profile: str = "quick", timesteps: int | None = None,
            rollout_run: int | None = None, resume: bool | str = False, force: bool = False,
            progress: Progress | None = None, trainer: str | None = None) -> TrainOutcome:
    """Train a GAIL (SAC or PPO generator) or BC learner from an experiment's expert rollouts.

    ``trainer``: the GAIL-SAC generator's update, ``"lean"`` (the default) or ``"sb3"``; ``"lockstep"``
    trains it as a lockstep group of one (:func:`imitate_lockstep`).
    """
    from capctl.agents import imitate as im

    cfg, ro = learner_config(store, matrix, exp=exp, method=method, learner=learner, expert_buffer=expert_buffer,
                             seed=seed, profile=profile, timesteps=timesteps, rollout_run=rollout_run, trainer=trainer)
    if cfg.get("trainer") == "lockstep":
        return imitate_lockstep(store, matrix, learners=[{"exp": exp, "seed": seed, "expert_buffer": expert_buffer,
                                                          "rollout_run": ro.id}], profile=profile,
                                timesteps=timesteps, resume=resume, force=force, progress=progress)[0]
    row = _open_learner(store, matrix, cfg, ro, resume=resume, force=force)
    if isinstance(row, TrainOutcome):
        return row
    rec, rdir, icfg = row.rec, row.rdir, row.icfg
    if method == "bc":
        with rec.recording(lambda: 0):
            policy = im.train_bc(row.spec, row.demos, icfg, seed=seed, log_dir=rdir / "log", on_epoch=rec.metrics)
            path = rdir / "policy.pt"
            im.save_bc_policy(policy, path)
            repo.add_artifact(store, row.run_id, "policy", path, step=icfg.bc_epochs)
        return TrainOutcome(row.run_id, "finished", 0)

    run = _gail_run(store, row, cfg)
    g, total, per_round = run.g, run.total, run.g.trainer.gen_train_timesteps
    import time

    t0 = time.perf_counter()
    with rec.recording(lambda: run.steps):
        while run.steps + per_round <= total:
            run.after_round(g.round(rec.metrics))
            if progress:
                progress(run.steps, total)
        run.finish()
    g.venv.close()
    dt = time.perf_counter() - t0
    return TrainOutcome(row.run_id, "finished", total, (run.steps - run.start) / dt if dt > 0 else None)


def imitate_lockstep(store: Store, matrix: Matrix, *, learners: list[dict[str, Any]], profile: str = "quick",
                     timesteps: int | None = None, resume: bool | str = False, force: bool = False,
                     progress: Progress | None = None) -> list[TrainOutcome]:
    """Train GAIL-SAC learners in one process, their generators in lockstep (``capctl.agents.gail_lockstep``).

    ``learners``: one dict per learner, ``{"exp", "seed", "expert_buffer" (None: all), "rollout_run"
    (None: the experiment's newest expert rollouts)}``. Each is recorded as :func:`imitate` records one
    (its row, curve, checkpoints with discriminator and replay buffer, final SAC zip), with
    ``"trainer": "lockstep"`` in its config. Learners that already finished are reported, not retrained.
    """
    import contextlib
    import json
    import time

    from capctl.agents.gail_lockstep import LockstepGAIL
    from capctl.agents.lockstep import capture_rng

    cfgs = [learner_config(store, matrix, exp=x["exp"], method="gail", learner="sac",
                           expert_buffer=x.get("expert_buffer"), seed=x["seed"], profile=profile,
                           timesteps=timesteps, rollout_run=x.get("rollout_run"), trainer="lockstep")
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
                stack.enter_context(r.rec.recording(lambda r=r: r.steps))
            lock.learn(on_episode=[r.rec.metrics for r in runs],
                       on_round=lambda i, step, stats, runs=runs: runs[i].after_round(stats),
                       on_progress=(lambda n, done=offset: progress(done + n, grand)) if progress else None)
            for r in runs:
                r.finish()
        dt = time.perf_counter() - t0
        rate = sum(r.steps - r.start for r in runs) / len(runs) / dt if dt > 0 else None
        for (k, r, _) in members:
            r.g.venv.close()
            outcomes[k] = TrainOutcome(r.run_id, "finished", r.total, rate)
        offset += sum(r.total for r in runs)
    if progress:
        progress(grand, grand)
    return [outcomes[k] for k in range(len(cfgs))]
