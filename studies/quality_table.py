"""Issue 7's learning-quality table: every finished quick-profile expert of experiment 1 in the
results database, by trainer and seed, with its checkpoint curve (``capctl evaluate --run ID
--checkpoints``) and its evaluation over T (``capctl evaluate --run ID``).

    python studies/quality_table.py [--db sqlite:///results/capctl.db]
"""

from __future__ import annotations

import argparse
import statistics

from capctl.report import queries
from capctl.store import repo
from capctl.store.db import Store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="sqlite:///results/capctl.db")
    ap.add_argument("--profile", default="quick")
    args = ap.parse_args()
    st = Store(args.db, create=False)
    runs = [r for r in queries.runs(st, ["expert"]) if r.status == "finished" and r.profile == args.profile
            and r.exp_key == "1"]
    evals = {r.parent_run_id: r for r in queries.runs(st, ["evaluation"]) if r.parent_run_id is not None
             and r.config.get("horizon_s") == 2500.0}
    means = queries.eval_means(st, [e.id for e in evals.values()])
    steps = (25_000, 50_000, 75_000, 100_000)
    print("| trainer | seed | run | " + " | ".join(f"{s // 1000}k (300 s)" for s in steps) + " | T = 2500 s |")
    print("| --- | ---: | ---: |" + " ---: |" * (len(steps) + 1))
    by_trainer: dict[str, list[float]] = {}
    for r in sorted(runs, key=lambda r: (r.config.get("trainer", "sb3"), r.seed)):
        curve = {(step, name): v for step, name, v in repo.metrics_of(st, r.id) if name.startswith("eval_300s/")}
        cells = [f"{curve[(s, 'eval_300s/duty_cycle')]:.3f} / {curve[(s, 'eval_300s/rms_deg')]:.1f}"
                 if (s, "eval_300s/duty_cycle") in curve else "" for s in steps]
        ev = evals.get(r.id)
        if ev is not None and ev.id in means:
            m = means[ev.id].means
            duty = m.get("duty_cycle", m.get("duty cycle"))
            rms = m.get("rms_deg", m.get("RMS"))
            cells.append(f"{duty:.3f} / {rms:.1f}")
            by_trainer.setdefault(r.config.get("trainer", "sb3"), []).append(rms)
        else:
            cells.append("")
        print(f"| {r.config.get('trainer', 'sb3')} | {r.seed} | {r.id} | " + " | ".join(cells) + " |")
    print()
    for t, rms in by_trainer.items():
        sd = statistics.stdev(rms) if len(rms) > 1 else float("nan")
        print(f"- {t}: RMS over T {statistics.mean(rms):.1f} +- {sd:.1f} deg (n = {len(rms)})")


if __name__ == "__main__":
    main()
