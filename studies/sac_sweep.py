"""Several :mod:`studies.sac_pace` measurements at once, trained in lockstep in one process.

Each variant is one SAC run (its own env, seed, buffers, discount) of the same network shape; the
runs share a process through :class:`capctl.agents.lockstep.LockstepSAC`, so four variants cost
about as much wall time as one and a half single runs. Every ``--eval-every`` steps each run's
deterministic policy is evaluated from the six evaluation states over ``--horizon`` seconds; one
JSON line per evaluation goes to ``--out`` (the same fields as ``sac_pace.py``).

    python studies/sac_sweep.py --timesteps 100000 --out results/studies/pace.jsonl \\
        --variant 'g095-s1:seed=1,gamma=0.95' --variant 'g099-s1:seed=1,gamma=0.99'

A variant is ``LABEL:key=value,...`` with ``[env]`` fields (observation=a+b for lists) and
``[algorithms.sac]`` fields, and ``seed``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from sac_pace import apply_overrides, record  # studies/ is on sys.path when this file runs

from capctl.agents.experts import TrainHooks, build_model, make_env, policy_function
from capctl.agents.lockstep import LockstepSAC, capture_rng
from capctl.config import load_matrix
from capctl.evaluation.batch import evaluate_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", default="1")
    ap.add_argument("--variant", action="append", required=True, metavar="LABEL:key=value,...")
    ap.add_argument("--timesteps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=25_000)
    ap.add_argument("--horizon", type=float, default=300.0)
    ap.add_argument("--out", type=Path, default=Path("results/studies/pace.jsonl"))
    ap.add_argument("--save-dir", type=Path, default=None, help="save each final model here as LABEL.zip")
    args = ap.parse_args()

    m = load_matrix()
    base_spec, base_algo = m.env_spec(args.exp), m.algorithm("sac")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    models, rngs, hooks, labels = [], [], [], []
    t0 = time.perf_counter()
    for v in args.variant:
        label, _, body = v.partition(":")
        items = [x for x in body.split(",") if x]
        seed = int(next((x.partition("=")[2] for x in items if x.startswith("seed=")), 0))
        spec, algo = apply_overrides([x for x in items if not x.startswith("seed=")], base_spec, base_algo,
                                     sep="+")
        eval_spec = spec.with_overrides(eval_horizon_s=args.horizon)
        models.append(build_model(algo, make_env(spec), seed, trainer="lean"))
        rngs.append(capture_rng())
        labels.append(label)
        lengths: list[float] = []

        def on_episode(step, vals, lengths=lengths):
            lengths.append(vals["train/episode_length"])

        def on_checkpoint(model, step, label=label, seed=seed, eval_spec=eval_spec, body=body, lengths=lengths):
            res = evaluate_policy(eval_spec, policy_function(model))
            record(args.out, res, lengths, label=label, exp=args.exp, seed=seed, trainer="lockstep",
                   set=body.split(","), timesteps=args.timesteps, step=step,
                   train_s=round(time.perf_counter() - t0, 1))

        hooks.append(TrainHooks(on_episode=on_episode, on_checkpoint=on_checkpoint, checkpoint_every=args.eval_every))
    LockstepSAC(models, [args.timesteps] * len(models), rngs, hooks).learn()
    if args.save_dir is not None:
        args.save_dir.mkdir(parents=True, exist_ok=True)
        for label, model in zip(labels, models):
            model.save(args.save_dir / f"{label}.zip")


if __name__ == "__main__":
    main()
