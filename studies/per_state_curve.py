"""An expert run's checkpoints, state by state: duty cycle / min angle from each of the six evaluation
states over a short horizon, one line per checkpoint (and the final weights).

``capctl evaluate --run ID --checkpoints`` records the *mean* over the six states; this prints the
states apart, to see how a seed fails (one state stuck far from the target while the others point,
or every state passing through the target without holding it). Nothing is written to the database.

    python studies/per_state_curve.py --run 7 [--from-step 200000] [--horizon 300]
"""

from __future__ import annotations

import argparse

from capctl import pipeline
from capctl.agents import experts
from capctl.config import env_spec_from_dict, load_matrix
from capctl.evaluation.batch import evaluate_policy
from capctl.store import repo
from capctl.store.db import Store, default_db_url


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=int, required=True, help="an expert run id")
    ap.add_argument("--from-step", type=int, default=0, help="skip checkpoints before this step")
    ap.add_argument("--horizon", type=float, default=300.0, help="seconds from each evaluation state")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL (default: CAPCTL_DB or results/capctl.db)")
    args = ap.parse_args()
    st = Store(args.db or default_db_url(), create=False)
    matrix = load_matrix()
    run = repo.get_run(st, args.run)
    spec = env_spec_from_dict(run.config["env"], matrix.env.model_path.parent).with_overrides(
        eval_horizon_s=args.horizon)
    algo = pipeline._algo_from(run.config["algo"])
    print(f"run {run.id}: duty / min deg over {args.horizon:g} s from evaluation states 1-6")
    for step, art in sorted(pipeline.model_candidates(st, run.id).items()):
        if step < args.from_step:
            continue
        model = experts.load_model(algo, repo.verified_artifact_path(st, art))
        res = evaluate_policy(spec, experts.policy_function(model))
        cells = "  ".join(f"{p['duty_cycle']:.2f} / {p['min_deg']:3.0f}" for p in res.per_state)
        print(f"{step:>9,}  {cells}", flush=True)


if __name__ == "__main__":
    main()
