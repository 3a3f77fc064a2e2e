"""What ``model_selection = "best_validation"`` would have handed on, for runs trained without it.

For each expert run: every verified checkpoint and the final model are scored from the validation
states (the quick profile's ``validation_seed`` and ``validation_horizon_s``; recorded in the run's
curve as ``val_<H>s/*``, exactly as a run with the selection records them), the best by
:func:`capctl.pipeline.ranked` is evaluated from the six *evaluation* states over T, and one JSON
line per run goes to stdout. The runs' artifacts are not changed.

    python studies/select_posthoc.py --run 37,38,39,40 [--profile quick]
"""

from __future__ import annotations

import argparse
import json

from capctl import pipeline
from capctl.agents import experts
from capctl.config import env_spec_from_dict, load_matrix
from capctl.evaluation.batch import evaluate_policy
from capctl.runs import spec_of
from capctl.store import repo
from capctl.store.db import Store, default_db_url


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="comma-separated expert run ids")
    ap.add_argument("--profile", default="quick", help="the profile whose validation settings to use")
    args = ap.parse_args()
    prof = load_matrix().profile(args.profile)
    sel = pipeline.profile_selection(prof, "best_validation").to_record()
    store = Store(default_db_url())
    for run_id in (int(x) for x in args.run.split(",")):
        run = repo.get_run(store, run_id)
        spec = env_spec_from_dict(run.config["env"], None)
        algo = spec_of(run.kind, run.config).algo
        final = repo.latest_artifact(store, run_id, "final_model") or repo.latest_artifact(store, run_id, "model")
        cands = pipeline.model_candidates(store, run_id)
        done = pipeline.validation_scores(store, run_id, sel)
        for step, art in sorted(cands.items()):
            if step not in done:
                model = experts.load_model(algo, repo.verified_artifact_path(store, art))
                repo.add_metrics(store, run_id, [(step, k, v) for k, v in pipeline.validate(model, spec, sel).items()])
        scores = pipeline.validation_scores(store, run_id, sel)
        best = pipeline.ranked({k: v for k, v in scores.items() if k in cands}, pipeline.rank_of(sel))[0]
        model = experts.load_model(algo, repo.verified_artifact_path(store, cands[best]))
        res = evaluate_policy(spec, experts.policy_function(model))
        final_res = None
        if final is not None and best != int(final.step):
            final_res = evaluate_policy(spec, experts.policy_function(
                experts.load_model(algo, repo.verified_artifact_path(store, final))))
        print(json.dumps({"run": run_id, "seed": run.seed, "selected_step": best,
                          "validation": {k: round(v, 4) for k, v in scores[best].items()},
                          "eval_T": {k: round(float(v), 4) for k, v in res.mean.items()},
                          "final_eval_T": None if final_res is None else
                          {k: round(float(v), 4) for k, v in final_res.mean.items()},
                          "horizon_s": spec.eval_horizon_s}), flush=True)


if __name__ == "__main__":
    main()
