"""Budget or draw? What a longer expert run would have handed on at a shorter budget.

A run of a longer budget (``capctl queue --timesteps N``) is another draw of SAC than the profile's
run of the same seed: its config differs, and a run from another machine or commit is another
trajectory anyway (``docs/bundles.md``, "Another CPU"). So comparing it with the shorter run mixes
budget and draw. Within one run they separate: for each budget given, the step its model selection
(``best_validation``, over the validation scores its checkpoints recorded) would have handed on
had the run stopped there, evaluated from the six evaluation states over T with
``capctl evaluate --run ID --step S`` (recorded as such an evaluation, reused when it is stored;
the reports never take it for the run's own). The run may still be training: its saved checkpoints
are evaluated as they are. One line per (run, budget) to stdout, a markdown table.

    python studies/budget_within_run.py --results /work/w16 --run 93,94 --budgets 600000,1200000
"""

from __future__ import annotations

import argparse
from pathlib import Path

from capctl import pipeline
from capctl.config import load_matrix
from capctl.store import repo
from capctl.store.db import Store, default_db_url


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--run", required=True, help="comma-separated expert run ids")
    ap.add_argument("--budgets", required=True, help="comma-separated budgets (steps)")
    a = ap.parse_args()
    m = load_matrix()
    store = Store(default_db_url(a.results), results_dir=a.results, create=False)
    print("| run | exp | budget | handed-on step | its validation duty | duty over T | RMS | per-state duty "
          "| evaluation |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | --- |")
    for run_id in (int(x) for x in a.run.split(",")):
        run = repo.get_run(store, run_id)
        sel = run.config.get("selection")
        if sel is None:
            raise SystemExit(f"run {run_id} has no model selection in its config: its handed-on model is its last")
        scores = pipeline.validation_scores(store, run_id, sel)
        cands = pipeline.model_candidates(store, run_id)
        for budget in (int(x) for x in a.budgets.split(",")):
            within = {k: v for k, v in scores.items() if k <= budget and k in cands}
            if budget > (run.timesteps_done or 0):
                print(f"| {run_id} | {run.config['experiment']} | {budget:,} | (not reached: "
                      f"{run.timesteps_done:,} steps so far) | | | | | |")
                continue
            step = pipeline.ranked(within, pipeline.rank_of(sel))[0]
            out = pipeline.evaluate(store, m, run_id=run_id, step=step, figure=False)
            rows = out.per_state
            duty = sum(r["duty_cycle"] for r in rows) / len(rows)
            rms = sum(r["rms_deg"] for r in rows) / len(rows)
            states = " ".join(f"{r['duty_cycle']:.3f}" for r in rows)
            print(f"| {run_id} | {run.config['experiment']} | {budget:,} | {step:,} | "
                  f"{within[step]['duty_cycle']:.3f} | {duty:.4f} | {rms:.2f} | {states} | "
                  f"{out.run_id}{' (stored)' if out.reused else ''} |", flush=True)
    store.dispose()


if __name__ == "__main__":
    main()
