"""How fast SAC learns an experiment under one choice of the matrix's open fields.

Trains one expert with the library (no results database: this is a measurement, not a run of
record) and evaluates the deterministic policy every ``--eval-every`` steps from the six
evaluation states over ``--horizon`` seconds, with the metrics from the true pointing error.
One JSON line per evaluation goes to ``--out``. ``docs/learning.md`` reports what these showed.

    python studies/sac_pace.py --label obs6 --set observation=target_body,rate_measured \\
        --timesteps 100000 --eval-every 25000 --out results/studies/pace.jsonl

``--set`` takes ``[env]`` fields (observation, rate_obs_scale_deg_s, init_near_target_fraction,
init_near_target_max_deg, max_episode_steps, ...) and ``[algorithms.sac]`` fields (gamma, ...).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from capctl.agents.experts import TrainHooks, build_model, make_env, policy_function, train
from capctl.config import load_matrix
from capctl.evaluation.batch import evaluate_policy
from capctl.sim.spec import SimSpec


def _parse(value: str, like, sep: str = ","):
    if isinstance(like, tuple):
        return tuple(value.split(sep))
    if isinstance(like, bool):
        return value.lower() in ("1", "true", "yes")
    return type(like)(value)


def record(out: Path, res, lengths: list[float], **fields) -> None:
    """Append one measurement (``fields`` plus the evaluation's mean metrics, the final error per
    state and the mean length of the last 20 training episodes) to ``out`` and print it."""
    row = {**fields, "horizon_s": round(float(res.time_s[-1]), 6),
           **{k: round(float(v), 4) for k, v in res.mean.items()},
           "final_deg": [round(f, 1) for f in res.alpha_deg[:, -1].tolist()],
           "mean_episode_length": sum(lengths[-20:]) / max(1, len(lengths[-20:]))}
    with out.open("a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row), flush=True)


def apply_overrides(items, spec: SimSpec, algo, sep: str = ","):
    """``key=value`` items onto an env spec (``[env]`` fields) and an algorithm preset (its fields)."""
    env_fields = {f.name for f in dataclasses.fields(SimSpec)}
    algo_fields = {f.name for f in dataclasses.fields(algo)}
    env_kw, algo_kw = {}, {}
    for item in items:
        key, _, value = item.partition("=")
        if key in env_fields:
            env_kw[key] = _parse(value, getattr(spec, key), sep)
        elif key in algo_fields:
            algo_kw[key] = _parse(value, getattr(algo, key), sep)
        else:
            raise SystemExit(f"unknown field {key!r}")
    return spec.with_overrides(**env_kw), dataclasses.replace(algo, **algo_kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", default="1")
    ap.add_argument("--label", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--timesteps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=25_000)
    ap.add_argument("--horizon", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trainer", default="lean", choices=("sb3", "lean"))
    ap.add_argument("--out", type=Path, default=Path("results/studies/pace.jsonl"))
    ap.add_argument("--save", type=Path, default=None, help="save the final model here (an SB3 zip)")
    ap.add_argument("--final-full-T", action="store_true", help="also evaluate the final model over the full T")
    args = ap.parse_args()

    m = load_matrix()
    spec = m.env_spec(args.exp)
    algo = m.algorithm("sac")
    spec, algo = apply_overrides(args.set, spec, algo)
    eval_spec = spec.with_overrides(eval_horizon_s=args.horizon)

    env = make_env(spec)
    model = build_model(algo, env, args.seed, trainer=args.trainer)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    episodes: list[float] = []

    def on_episode(step: int, vals: dict[str, float]) -> None:
        episodes.append(vals["train/episode_length"])

    def on_checkpoint(model, step: int, full: bool = False) -> None:
        train_s = time.perf_counter() - t0
        res = evaluate_policy(spec if full else eval_spec, policy_function(model))
        record(args.out, res, episodes, label=args.label, exp=args.exp, seed=args.seed, trainer=args.trainer,
               set=args.set, timesteps=args.timesteps, step=step, train_s=round(train_s, 1))

    train(model, args.timesteps, TrainHooks(on_episode=on_episode, on_checkpoint=on_checkpoint,
                                            checkpoint_every=args.eval_every))
    if args.save is not None:
        model.save(args.save)
    if args.final_full_T:
        on_checkpoint(model, model.num_timesteps, full=True)


if __name__ == "__main__":
    main()
