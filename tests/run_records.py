"""Real-shaped run configs for tests that write synthetic rows (no training): each built as its typed
spec (capctl.runs) from the matrix, so that the reports read them as they read a real run's."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from capctl import pipeline
from capctl.config import Matrix
from capctl.runs import EnvRecord, EvaluationSpec, ExpertSpec, LearnerSpec, RolloutSpec


def record(matrix: Matrix, kind: str, exp: str, *, profile: str = "smoke", t: float | None = None,
           parent: int | None = None, seed: int | None = None, algo: dict[str, Any] | None = None,
           reward: str = "refined", **fields: Any) -> dict[str, Any]:
    """The config a run of ``kind`` of experiment ``exp`` records under ``profile``, its env's T set
    to ``t`` (the profile's where None); ``parent`` is the evaluated run (evaluation), the expert
    (rollout) or the rollout (learner); ``algo``: ``{"kind": ...}`` of an expert; other ``fields``
    replace the spec's (``horizon_s``, ``controller``, ``method``, ``learner``, ``expert_buffer``,
    ``expert_run``)."""
    key = matrix.experiment(exp).key
    env = matrix.env_spec(key, profile=profile, reward=None if reward == matrix.env.reward_name else reward)
    if t is not None:
        env = env.with_overrides(eval_horizon_s=float(t))
    rec = EnvRecord.from_record(pipeline.env_spec_to_dict(env))
    seed = seed or 0
    if kind == "expert":
        name = next(n for n, a in matrix.algorithms.items() if a.kind == (algo or {}).get("kind", "sac"))
        base = pipeline.expert_config(matrix, key, name, None if reward == matrix.env.reward_name else reward, seed,
                                      profile, None)
        spec = replace(ExpertSpec.from_record(base), env=rec, **fields)
    elif kind == "evaluation":
        spec = EvaluationSpec(experiment=key, controller=fields.pop("controller", None), policy_run=parent, env=rec,
                              horizon_s=float(fields.pop("horizon_s", env.eval_horizon_s)), **fields)
    elif kind == "rollout":
        spec = RolloutSpec(experiment=key, expert_run=parent, episodes=2, timesteps=None, seed=seed, env=rec, **fields)
    elif kind == "learner":
        p = matrix.profile(profile)
        method = fields.pop("method", "gail")
        steps = matrix.budget(key, profile)
        spec = LearnerSpec(method=method, learner=fields.pop("learner", "sac") if method == "gail" else None,
                           experiment=key, rollout_run=parent if parent is not None else 0,
                           expert_run=fields.pop("expert_run", None), expert_buffer=fields.pop("expert_buffer", None),
                           seed=seed, profile=profile, total_timesteps=steps if method == "gail" else None,
                           algo=matrix.algorithm("sac"), imitation=matrix.imitation_for(profile), env=rec,
                           checkpoint_every=min(p.checkpoint_every, steps), **fields)
    else:
        raise ValueError(f"no run kind {kind!r}")
    return spec.to_record()
