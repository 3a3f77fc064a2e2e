"""The matrix as jobs: which runs the pipeline of an experiment needs, queued with their dependencies
(idempotent: a job is keyed by its stage, arguments and dependencies, and a done job whose run is not
what those arguments make now is superseded by the job of the new config)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from capctl.config import Matrix, gail_round_steps
from capctl.errors import UserError
from capctl.paper import ABLATIONS as PAPER_ABLATIONS
from capctl.paper import LEARNER_EXPERIMENTS
from capctl.runs import spec_of
from capctl.store import jobs, repo
from capctl.store.db import Store

STAGES = ("expert", "rollout", "imitate", "evaluate")
TRAINERS = ("lean", "lockstep", "sb3")
#: a GAIL-SAC learner's trainers in a job: the experts', ``lean-sb3adam`` (the lean update with SB3's
#: per-tensor Adam: SB3's learner bit for bit, docs/imitation.md) and ``lockstep-sb3adam`` (that
#: update stacked, as ``lockstep`` stacks the fused one), which experts do not have
LEARNER_TRAINERS = (*TRAINERS, "lean-sb3adam", "lockstep-sb3adam")
#: what a GAIL-SAC learner job that names no trainer trains with: the learners' default when the
#: trainer became part of a job. Jobs record any other trainer, the learners' default since issue 19
#: (``lean-sb3adam``) included, so a job queued before that change means what it meant then.
JOB_LEARNER_TRAINER = "lean"
#: what a DDPG expert job that names no trainer trains with: SB3's own update, DDPG's only trainer
#: until session 20. Jobs record the default since (``lean``: LeanDDPG, SB3's DDPG bit for bit), so a
#: job queued before means what it meant then.
JOB_DDPG_TRAINER = "sb3"
ABLATIONS = ("algo", "reward", "learner", "expert-buffer")


def _key(stage: str, spec: dict[str, Any], deps: Sequence[int]) -> str:
    blob = json.dumps({"stage": stage, "spec": spec, "deps": sorted(deps)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def add_job(store: Store, stage: str, experiment: str, label: str, spec: dict[str, Any],
            deps: Sequence[int] = (), max_attempts: int = 3, done_run: int | None = None,
            makes: str | None = None) -> tuple[int, bool]:
    """Queue a job (or find the identical one); ``(id, created)``. ``done_run`` adds it as done;
    ``makes`` (the config hash of the run it makes now) supersedes a done job of the same arguments
    whose run is of another config (:func:`capctl.store.jobs.add_job`)."""
    return jobs.add_job(store, _key(stage, spec, deps), stage, experiment, label, spec, deps=deps,
                        max_attempts=max_attempts, done_run=done_run, makes=makes)


def parse_experiments(matrix: Matrix, text: str) -> list[str]:
    """``all`` (every experiment and variant), ``1-14``, ``1,3,11:1e-2``: experiment keys of the matrix."""
    if text.strip() == "all":
        return [e.key for e in matrix.experiments]
    keys: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part and ":" not in part:
            lo, hi = part.split("-", 1)
            if not (lo.isdigit() and hi.isdigit()) or int(lo) > int(hi):
                raise UserError(f"bad experiment range {part!r} (e.g. 1-14)")
            keys += [matrix.experiment(i).key for i in range(int(lo), int(hi) + 1)]
        elif part:
            keys.append(matrix.experiment(part).key)
    return list(dict.fromkeys(keys))


@dataclass(frozen=True)
class Expansion:
    jobs: list[int]
    created: int


def expand(store: Store, matrix: Matrix, *, experiments: Sequence[str], stages: Sequence[str] = STAGES,
           ablations: Sequence[str] = (), seeds: Sequence[int] = (0,), profile: str = "quick",
           baseline: bool = True, max_attempts: int = 3, trainer: str | None = None,
           learner_trainer: str | None = None, timesteps: int | None = None,
           variants_only: bool = False) -> Expansion:
    """Queue the pipeline for these experiments (idempotent: queuing twice adds nothing).

    ``trainer`` fixes how the SAC experts and GAIL-SAC learners train (``lean``, ``lockstep``,
    ``sb3``; None: each one's default, :func:`capctl.pipeline.default_trainer`). It is part of the
    job, so the run a job makes never depends on the worker that claims it: only ``lockstep`` jobs
    train together under ``capctl run --lockstep N``, and one of them alone is a lockstep group of one.
    DDPG experts train alone, with SB3's own update under ``sb3`` and LeanDDPG (SB3's DDPG bit for
    bit) under any other; GAIL-PPO learners have one trainer and ignore it. ``learner_trainer``
    (default: ``trainer``) is the GAIL-SAC learners' alone, and may also be ``lean-sb3adam``.
    ``timesteps`` overrides the experts' budget (not the learners': a learner of such an expert trains
    the profile's); it is part of each expert job and of its run's config, so those experts are runs of
    their own identity beside the profile's. ``variants_only``: the ablations' variant runs only (DDPG
    and previous-reward experts, PPO and smaller-buffer learners, their evaluations), not the matrix's
    own runs beside them; the jobs a variant reads (the SAC expert and its rollouts of a learner
    variant) are still found, or queued.
    """
    if variants_only and not ablations:
        raise UserError("variants only: the ablations' variant runs, and no ablation is named")
    if timesteps is not None and timesteps <= 0:
        raise UserError(f"timesteps must be > 0, got {timesteps}")
    lt = _check_trainer(trainer, learner_trainer)
    _check_stages(stages)
    bad = [a for a in ablations if a not in ABLATIONS]
    if bad:
        raise UserError(f"unknown ablation(s) {', '.join(bad)}; known: {', '.join(ABLATIONS)}")
    matrix.profile(profile)
    add = _Adder(store, max_attempts)

    def evaluate(target: int, key: str, label: str) -> None:
        if "evaluate" in stages:
            _evaluate_job(add, store, matrix, key, label, profile, target)

    for key in experiments:
        e = matrix.experiment(key)
        if baseline and "evaluate" in stages and not variants_only:
            _pd_job(add, store, matrix, e.key, profile)
        # the paper's rules (capctl.paper) say which experiment gets which run
        learner_variants = []
        if "learner" in ablations and e.key in PAPER_ABLATIONS["learner"].experiments:
            learner_variants.append(("ppo", None))
        if "expert-buffer" in ablations and e.key in PAPER_ABLATIONS["expert-buffer"].experiments:
            learner_variants.append(("sac", matrix.imitation_for(profile).ablation_expert_buffer))
        learners = learner_variants if variants_only else [("sac", None), *learner_variants]
        for seed in seeds:
            variants = [("sac", None)]
            if "algo" in ablations and e.key in PAPER_ABLATIONS["algo"].experiments:
                variants.append(("ddpg", None))
            if "reward" in ablations and e.key in PAPER_ABLATIONS["reward"].experiments:
                variants.append(("sac", "previous"))
            for algo, reward in variants:
                if not ({"expert", "rollout", "imitate"} & set(stages)) and "evaluate" not in stages:
                    continue
                own = (algo, reward) == ("sac", None)  # the matrix's own expert, not a variant
                if own and variants_only and not (learners and e.key in LEARNER_EXPERIMENTS and "imitate" in stages):
                    continue
                ex, label = _expert_job(add, store, matrix, e.key, algo, reward, seed, profile, trainer, timesteps)
                if not (own and variants_only):
                    evaluate(ex, e.key, label)
                if algo != "sac" or reward is not None or e.key not in LEARNER_EXPERIMENTS:
                    continue
                if not ({"rollout", "imitate"} & set(stages)):
                    continue
                ro = _rollout_job(add, e.key, seed, ex)
                if "imitate" not in stages:
                    continue
                for learner, buf in learners:
                    lj, llabel = _learner_job(add, matrix, e.key, learner, buf, seed, profile, lt, ro)
                    evaluate(lj, e.key, llabel)
    return add.expansion()


def _check_stages(stages: Iterable[str]) -> None:
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; known: {', '.join(STAGES)}")


def _check_trainer(trainer: str | None, learner_trainer: str | None = None) -> str | None:
    """Refuse an unknown trainer (before anything is queued); the learners' trainer."""
    if trainer is not None and trainer not in TRAINERS:
        hint = (f"; {trainer} is a GAIL-SAC learner's trainer (experts have none): make it the learners' "
                f"(`capctl queue --learner-trainer {trainer}`)" if trainer in LEARNER_TRAINERS else "")
        raise UserError(f"unknown trainer {trainer!r}; known: {', '.join(TRAINERS)}{hint}")
    if learner_trainer is not None and learner_trainer not in LEARNER_TRAINERS:
        raise UserError(f"unknown learner trainer {learner_trainer!r}; known: {', '.join(LEARNER_TRAINERS)}")
    return learner_trainer if learner_trainer is not None else trainer


class _Adder:
    """:func:`add_job` for one expansion: the jobs it queued or found, and how many were new."""

    def __init__(self, store: Store, max_attempts: int) -> None:
        self.store, self.max_attempts = store, max_attempts
        self.ids: list[int] = []
        self.created = 0

    def __call__(self, *a, **k) -> int:
        jid, new = add_job(self.store, *a, max_attempts=self.max_attempts, **k)
        self.ids.append(jid)
        self.created += new
        return jid

    def expansion(self) -> Expansion:
        return Expansion(self.ids, self.created)


# the jobs of one run each, as expand and queue_missing queue them (``add``: add_job less its store)
# an evaluation job whose evaluation is stored is added as done (the run a worker would return at
# once), so that ``capctl status`` counts only the work left, as it does for a finished expert
def _pd_job(add, store: Store, matrix: Matrix, exp: str, profile: str) -> int:
    from capctl import pipeline

    makes, done = pipeline.evaluation_identity(store, matrix, exp=exp, controller="pd", profile=profile)
    return add("evaluate", exp, f"evaluate pd exp {exp}", {"exp": exp, "profile": profile, "controller": "pd"},
               done_run=done, makes=makes)


def _evaluate_job(add, store: Store, matrix: Matrix, exp: str, label: str, profile: str, target: int) -> int:
    from capctl import pipeline

    dep = jobs.get_job(store, target)
    makes, done = (pipeline.evaluation_identity(store, matrix, run_id=dep.run_id, profile=profile)
                   if dep is not None and dep.status == "done" and dep.run_id is not None else (None, None))
    return add("evaluate", exp, f"evaluate {label}", {"exp": exp, "profile": profile, "of": "dependency"},
               deps=[target], done_run=done, makes=makes)


def _expert_job(add, store: Store, matrix: Matrix, exp: str, algo: str, reward: str | None, seed: int, profile: str,
                trainer: str | None, timesteps: int | None = None) -> tuple[int, str]:
    """The expert job of this config (added as done when a finished run of it exists); (id, label)."""
    from capctl import pipeline

    spec = {"exp": exp, "algo": algo, "reward": reward, "seed": seed, "profile": profile}
    if timesteps is not None:
        spec["timesteps"] = timesteps
    kind = matrix.algorithm(algo).kind
    if kind == "sac":
        t = _job_trainer(trainer, pipeline.default_trainer(kind))
    else:  # DDPG trains alone: lean (its default; also where SAC's experts train in lockstep) or sb3
        t = _job_trainer("sb3" if trainer == "sb3" else pipeline.default_trainer(kind), JOB_DDPG_TRAINER)
    if t is not None:
        spec["trainer"] = t
    cfg = pipeline.expert_config(matrix, exp, algo, reward, seed, profile, timesteps, t)
    makes = repo.config_hash(cfg)
    done = repo.find_run(store, makes, "expert", ["finished"])
    label = f"expert {algo}{'/' + reward if reward else ''} exp {exp} seed {seed}{f' ({t})' if t else ''}"
    if timesteps is not None:
        label += f" ({timesteps:,} steps)"
    # the budget is not in the job's arguments (the matrix says it when the job runs), so a change of
    # it reaches a done job through ``makes``: a job of the new budget, and new jobs downstream of it
    return add("expert", exp, label, spec, done_run=done.id if done else None, makes=makes), label


def _rollout_job(add, exp: str, seed: int, expert_job: int) -> int:
    return add("rollout", exp, f"rollout exp {exp} seed {seed}", {"exp": exp, "seed": seed}, deps=[expert_job])


def _learner_job(add, matrix: Matrix, exp: str, learner: str, buf: int | None, seed: int, profile: str,
                 trainer: str | None, rollout_job: int) -> tuple[int, str]:
    from capctl import pipeline

    lspec = {"exp": exp, "method": "gail", "learner": learner, "expert_buffer": buf, "seed": seed,
             "profile": profile}
    lt = (_job_trainer(trainer or pipeline.default_learner_trainer("gail", learner), JOB_LEARNER_TRAINER)
          if learner == "sac" else None)
    if lt is not None:
        lspec["trainer"] = lt
    label = f"gail-{learner}{f' buffer {buf}' if buf else ''} exp {exp} seed {seed}{f' ({lt})' if lt else ''}"
    round_steps = gail_round_steps(matrix.algorithm(learner), matrix.imitation_for(profile))
    if matrix.budget(exp, profile) < round_steps:
        # a profile whose budget is shorter than one GAIL round (smoke's 600 steps against a PPO
        # rollout of 2048) trains one round, as the report's command for this row says
        lspec["timesteps"] = round_steps
        label += f" ({round_steps} steps)"
    return add("imitate", exp, label, lspec, deps=[rollout_job]), label


def queue_missing(store: Store, matrix: Matrix, missing: Iterable[Any], *, profile: str, seeds: Sequence[int] = (0,),
                  max_attempts: int = 3, trainer: str | None = None,
                  learner_trainer: str | None = None) -> Expansion:
    """Queue exactly the runs a report lacks (its ``Missing`` entries, :mod:`capctl.report.tables`).

    A finished run that lacks only its evaluation at T gets an evaluation job of that run; a row with
    no finished run, the jobs that make one (for each of ``seeds``: a learner's expert and rollouts
    are reused where they exist); an interrupted, failed or stale run, the job that resumes it (its
    seed). A row whose run is still running, or that is no run of a role, queues nothing. Idempotent.
    ``trainer`` and ``learner_trainer`` as for :func:`expand`."""
    lt = _check_trainer(trainer, learner_trainer)
    matrix.profile(profile)
    add = _Adder(store, max_attempts)

    for m in missing:
        role = m.role
        if role is None or not m.commands:  # not a run of a role, or one still running
            continue
        run = repo.get_run(store, m.run_id) if getattr(m, "run_id", None) is not None else None
        if run is not None and run.status == "finished":  # made; only its evaluation at T is missing
            add("evaluate", m.exp, f"evaluate {run.kind} run {run.id}",
                {"exp": m.exp, "profile": run.profile, "run": run.id})
            continue
        if role.kind == "pd":
            _pd_job(add, store, matrix, m.exp, profile)
            continue
        # a broken run is resumed by the job of its own config (its seed and trainer: SB3's own, which
        # a run records as no trainer, is named in the job, since the queue's default is lean)
        t = spec_of(run.kind, run.config).trainer if run is not None else (trainer if role.kind == "expert" else lt)
        for seed in ([run.seed or 0] if run is not None else seeds):
            if role.kind == "expert":
                algo = next((n for n, a in matrix.algorithms.items() if a.kind == role.algo), role.algo)
                reward = None if role.reward == matrix.env.reward_name else role.reward
                ex, label = _expert_job(add, store, matrix, m.exp, algo, reward, seed, profile, t)
                _evaluate_job(add, store, matrix, m.exp, label, profile, ex)
            else:
                ex, _ = _expert_job(add, store, matrix, m.exp, "sac", None, seed, profile, trainer)
                lj, label = _learner_job(add, matrix, m.exp, role.learner, role.expert_buffer, seed, profile, t,
                                         _rollout_job(add, m.exp, seed, ex))
                _evaluate_job(add, store, matrix, m.exp, label, profile, lj)
    return add.expansion()


def job_expert_trainer(matrix: Matrix, spec: dict[str, Any]) -> str | None:
    """The trainer an expert job's run trains with (``spec``: the job's): the one it names, else
    :data:`JOB_DDPG_TRAINER` for a DDPG expert, else None (SAC's default, which has not changed)."""
    if "trainer" in spec:
        return spec["trainer"]
    return None if matrix.algorithm(spec["algo"]).kind == "sac" else JOB_DDPG_TRAINER


def job_learner_trainer(spec: dict[str, Any]) -> str | None:
    """The trainer a learner job's run trains with (``spec``: the job's): the one it names, else
    :data:`JOB_LEARNER_TRAINER` for a GAIL-SAC learner, else None (the learner's only one)."""
    if "trainer" in spec:
        return spec["trainer"]
    return JOB_LEARNER_TRAINER if spec.get("method") == "gail" and spec.get("learner") == "sac" else None


def _job_trainer(asked: str | None, default: str | None) -> str | None:
    """The trainer a job records: none for its default (so that jobs queued before trainers were
    part of a job keep their keys) or where the run has a single trainer (``default`` None)."""
    if asked is None or default is None or asked == default:
        return None
    return asked


def dequeue(store: Store, matrix: Matrix, *, job_ids: Sequence[int] | None = None,
            experiments: Sequence[str] | None = None, stages: Sequence[str] | None = None,
            dry_run: bool = False) -> list[Any]:
    """Take queued jobs off the queue: those that match every filter given (job ids, experiment keys,
    stages), and every queued job that depends on one of them, since it could never run. The jobs
    removed (or, with ``dry_run``, those that would be), by id.

    Only queued jobs go: a running, done or failed job named by id is refused (nothing removed), and
    no run or file is touched: a job handed back with its run interrupted leaves that run as it is,
    so queuing the same job again (the same key) resumes it. Removing is all or nothing."""
    if job_ids is None and experiments is None and stages is None:
        raise UserError("say which queued jobs to remove: job ids, experiments and/or stages")
    _check_stages(stages or ())
    every = {j.id: j for j in jobs.all_jobs(store)}
    for jid in job_ids or ():
        job = every.get(jid)
        if job is None:
            raise UserError(f"no job {jid} in the queue")
        if job.status != "queued":
            hint = "stop its worker first (it hands the job back)" if job.status == "running" else "only queued jobs go"
            raise UserError(f"job {jid} ({job.label}) is {job.status}: {hint}; nothing removed")
    keys = None if experiments is None else {matrix.experiment(k).key for k in experiments}
    chosen = [j for j in every.values() if j.status == "queued"
              and (job_ids is None or j.id in job_ids) and (keys is None or j.experiment in keys)
              and (stages is None or j.stage in stages)]
    after = jobs.dependents(store, [j.id for j in chosen])
    held = {jid: st for jid, st in after.items() if st != "queued"}
    if held:  # a job runs only when its dependencies are done, so this means the queue was changed by hand
        raise UserError(f"job(s) {', '.join(map(str, sorted(held)))} depend on the jobs named but are not queued; "
                        "nothing removed")
    ids = sorted({j.id for j in chosen} | set(after))
    if ids and not dry_run and not jobs.remove_queued(store, ids):
        raise UserError("the queue changed meanwhile (a worker claimed one of these jobs); nothing removed: "
                        "look again (capctl status) and repeat")
    return [every[i] for i in ids]
