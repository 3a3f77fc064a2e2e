"""What the experts' ``best_validation`` rule would hand on for a learner, which hands on its last weights.

For each GAIL-SAC learner run (or expert run, of any algorithm) that still has its checkpoints (a
working database; a bundle ships the handed-on model only): its checkpoints and final weights are
scored from the profile's *validation* states (``validation_seed``, ``validation_horizon_s``; never
the evaluation states, which must not choose), ranked as the selection ranks them
(:func:`capctl.pipeline.ranked`: validation duty, then RMS, then the latest, or the profile's
``validation_rank``), and the best is evaluated from the six evaluation states over T beside the
final weights' stored evaluation. One markdown row per run; nothing is written to the database (the
runs' curves stay as trained). ``--states N`` scores from N validation states in place of the
profile's (``validation_states``, else the experiment's six): the same seed, so the first six of N
are the six. ``--horizon S`` scores over S seconds in place of ``validation_horizon_s``. For a
learner that selected its weights, "over T: final" is the stored evaluation of its final weights
(``capctl evaluate --run ID --step N``; an expert has none: "-").

    python studies/learner_selection.py --results /work/w25 --run 113,115 [--profile quick] [--states 12]
        [--horizon 1000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from capctl import pipeline
from capctl.agents import experts
from capctl.config import env_spec_from_dict, load_matrix
from capctl.evaluation.batch import evaluate_policy
from capctl.runs import spec_of
from capctl.store import queries, repo
from capctl.store.db import Store, default_db_url


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--run", required=True, help="comma-separated GAIL-SAC learner or expert run ids")
    ap.add_argument("--profile", default="quick", help="the profile whose validation settings to use")
    ap.add_argument("--states", type=int, default=0, help="validation states (default: the profile's)")
    ap.add_argument("--horizon", type=float, default=0.0,
                    help="validation horizon in s (default: the profile's validation_horizon_s)")
    a = ap.parse_args()
    prof = load_matrix().profile(a.profile)
    sel = pipeline.profile_selection(prof, "best_validation").to_record()
    if a.states:
        sel["states"] = a.states
    if a.horizon:
        sel["horizon_s"] = a.horizon
    store = Store(default_db_url(a.results), results_dir=a.results, create=False)
    print("| run | exp | checkpoints scored | validation duty: final / best (step) | over T: final | over T: best "
          "| best's states over T |")
    print("| --- | --- | ---: | --- | ---: | ---: | --- |")
    for run_id in (int(x) for x in a.run.split(",")):
        run = repo.get_run(store, run_id)
        if run is None or not (run.kind == "expert" or (run.kind == "learner" and run.config.get("learner") == "sac")):
            raise SystemExit(f"run {run_id} is not a GAIL-SAC learner or an expert in {a.results}")
        spec = env_spec_from_dict(run.config["env"], None)
        algo = spec_of(run.kind, run.config).algo
        cands = pipeline.model_candidates(store, run_id)
        scores = {}
        for step, art in sorted(cands.items()):
            model = experts.load_model(algo, repo.verified_artifact_path(store, art))
            scores[step] = {k.split("/", 1)[1]: v for k, v in pipeline.validate(model, spec, sel).items()}
        best = pipeline.ranked(scores, pipeline.rank_of(sel))[0]
        final = max(cands)
        res = evaluate_policy(spec, experts.policy_function(
            experts.load_model(algo, repo.verified_artifact_path(store, cands[best]))))
        # the final weights' stored evaluation: the run's own where it hands them on, else a step evaluation
        want = final if run.config.get("selection") else None
        stored = [e for e in repo.list_runs(store, kind="evaluation")
                  if e.parent_run_id == run_id and e.status == "finished" and e.config.get("policy_step") == want]
        final_T = (f"{sum(r['duty_cycle'] for r in queries.eval_rows(store, stored[-1].id)) / 6:.3f}"
                   if stored else "-")
        states = " ".join(f"{p['duty_cycle']:.3f}" for p in res.per_state)
        print(f"| {run_id} | {run.config['experiment']} | {len(scores)} | {scores[final]['duty_cycle']:.3f} / "
              f"{scores[best]['duty_cycle']:.3f} ({best:,}) | {final_T} | {res.mean['duty_cycle']:.3f} | {states} |",
              flush=True)
    store.dispose()


if __name__ == "__main__":
    main()
