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
from capctl.config import load_matrix
from capctl.store.db import Store, default_db_url


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=int, required=True, help="an expert run id")
    ap.add_argument("--from-step", type=int, default=0, help="skip checkpoints before this step")
    ap.add_argument("--horizon", type=float, default=300.0, help="seconds from each evaluation state")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL (default: CAPCTL_DB or results/capctl.db)")
    args = ap.parse_args()
    st = Store(args.db or default_db_url(), create=False)
    early = {s for s in pipeline.model_candidates(st, args.run) if s < args.from_step}
    print(f"run {args.run}: duty / min deg over {args.horizon:g} s from evaluation states 1-6")
    for step, res in pipeline.checkpoint_evaluations(st, load_matrix(), run_id=args.run, horizon_s=args.horizon,
                                                     skip=early):
        cells = "  ".join(f"{p['duty_cycle']:.2f} / {p['min_deg']:3.0f}" for p in res.per_state)
        print(f"{step:>9,}  {cells}", flush=True)


if __name__ == "__main__":
    main()
