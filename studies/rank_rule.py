"""What ``validation_rank = "rms_deg"`` would hand on, beside the duty-first rule every run used.

For each finished expert and GAIL learner that selected its weights (``best_validation``), its own
stored validation scores (``val_<H>s/*`` in its curve, under its own selection) are ranked both
ways (:func:`capctl.pipeline.ranked`): duty first (the rule it ran) and RMS first. Nothing is scored
again, so this reads a shipped bundle as well as a working database. Where the two picks differ
and the RMS-first weights are still there (a working database keeps the checkpoints; a bundle
ships the handed-on model only), ``--evaluate`` evaluates them from the six evaluation states over
T, beside the run's stored evaluation. One markdown row per run; nothing is written.

    python studies/rank_rule.py --results /work/w27 [--run 24,37] [--evaluate]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from capctl import pipeline
from capctl.agents import experts
from capctl.config import env_spec_from_dict
from capctl.errors import CapctlError
from capctl.evaluation.batch import evaluate_policy
from capctl.runs import spec_of
from capctl.store import queries, repo
from capctl.store.db import Store, default_db_url


def _stored_duty(store: Store, run_id: int) -> str:
    """The mean duty over T of the run's own evaluation (not a step evaluation), or '-'."""
    evs = [e for e in repo.list_runs(store, kind="evaluation")
           if e.parent_run_id == run_id and e.status == "finished" and e.config.get("policy_step") is None]
    if not evs:
        return "-"
    rows = queries.eval_rows(store, evs[-1].id)
    return f"{sum(r['duty_cycle'] for r in rows) / len(rows):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--run", default="", help="comma-separated run ids (default: every selecting run)")
    ap.add_argument("--evaluate", action="store_true", help="evaluate the RMS-first weights over T where they differ")
    a = ap.parse_args()
    store = Store(default_db_url(a.results), results_dir=a.results, create=False)
    want = {int(x) for x in a.run.split(",") if x}
    runs = [r for r in repo.list_runs(store) if r.kind in ("expert", "learner") and r.status == "finished"
            and (r.config.get("selection") or {}).get("rule") == "best_validation" and (not want or r.id in want)]
    print("| run | kind | exp | algo | duty first: step (val duty, RMS) | RMS first: step (val duty, RMS) "
          "| over T: duty first | over T: RMS first |")
    print("| --- | --- | --- | --- | --- | --- | ---: | ---: |")
    same = 0
    for run in runs:
        sel = run.config["selection"]
        scores = pipeline.validation_scores(store, run.id, sel)
        if not scores:
            continue
        duty, rms = pipeline.ranked(scores, "duty_cycle")[0], pipeline.ranked(scores, "rms_deg")[0]
        same += duty == rms
        over_t = "(same)" if duty == rms else "-"
        if duty != rms and a.evaluate:
            art = pipeline.model_candidates(store, run.id).get(rms)
            try:
                path = repo.verified_artifact_path(store, art) if art is not None else None
            except CapctlError:
                path = None
            if path is not None:
                spec = env_spec_from_dict(run.config["env"], None)
                model = experts.load_model(spec_of(run.kind, run.config).algo, path)
                over_t = f"{evaluate_policy(spec, experts.policy_function(model)).mean['duty_cycle']:.3f}"
        what = run.config.get("algo", {}).get("name") if run.kind == "expert" else f"gail-{run.config.get('learner')}"
        if run.reward and run.reward != "refined":
            what += f", {run.reward} reward"
        print(f"| {run.id} | {run.kind} | {run.config['experiment']} | {what} | {duty:,} "
              f"({scores[duty]['duty_cycle']:.3f}, {scores[duty]['rms_deg']:.2f}) | {rms:,} "
              f"({scores[rms]['duty_cycle']:.3f}, {scores[rms]['rms_deg']:.2f}) | {_stored_duty(store, run.id)} "
              f"| {over_t} |", flush=True)
    print(f"\n{same} of {len(runs)} selecting runs pick the same weights under both ranks")
    store.dispose()


if __name__ == "__main__":
    main()
