"""How each state of an evaluation moves: a hold, a cycle across the beam's edge, or a park outside it.

A duty cycle says how long the antenna was within the threshold, not how: 0.45 may be a hold that
was reached late or a limit cycle that passes through the beam every minute. This reads the
evaluation's stored trace (the true pointing error alpha(t) from each of the six states,
:func:`capctl.report.traces.load_trace`, sha256-checked) and prints, per state, the duty cycle, when
the antenna first entered the beam, how often it entered it, the median time between entries,
and the range and mean of alpha over the second half of T (where a hold or a cycle has settled).
Nothing is trained or written; neither torch nor MuJoCo is imported.

    python studies/trace_motion.py --results results/quick --run 110 [--threshold 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from capctl.evaluation.metrics import THRESHOLD_DEG, trace_metrics
from capctl.report.traces import load_trace
from capctl.store import repo
from capctl.store.db import Store, default_db_url


def motion(time_s: np.ndarray, alpha_deg: np.ndarray, threshold_deg: float) -> dict[str, float]:
    """One state's motion (``alpha_deg`` over ``time_s``): see the module's text. Inside the beam is
    what the duty cycle counts (:func:`capctl.evaluation.metrics.trace_metrics`: alpha <= threshold)."""
    inside = alpha_deg <= threshold_deg
    entries = np.flatnonzero(inside[1:] & ~inside[:-1]) + 1
    if inside[0]:
        entries = np.concatenate([[0], entries])
    late = time_s >= time_s[-1] / 2
    return {"duty": trace_metrics(alpha_deg, threshold_deg)["duty_cycle"],
            "first_s": float(time_s[entries[0]]) if len(entries) else float("nan"),
            "entries": float(len(entries)),
            "period_s": float(np.median(np.diff(time_s[entries]))) if len(entries) > 2 else float("nan"),
            "late_min": float(alpha_deg[late].min()), "late_max": float(alpha_deg[late].max()),
            "late_mean": float(alpha_deg[late].mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--run", required=True, help="comma-separated evaluation run ids")
    ap.add_argument("--threshold", type=float, default=THRESHOLD_DEG, help="the beam's half-angle, deg")
    a = ap.parse_args()
    store = Store(default_db_url(a.results), results_dir=a.results, create=False)
    print("| evaluation | exp | state | alpha(0) | duty | first in beam (s) | entries | median between (s) "
          "| second half: min-max (mean), deg |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for run_id in (int(x) for x in a.run.split(",")):
        run = repo.get_run(store, run_id)
        if run is None or run.kind != "evaluation":
            raise SystemExit(f"run {run_id} is not an evaluation in {a.results}")
        t, alpha = load_trace(store, run_id)
        for i, x in enumerate(alpha, start=1):
            m = motion(t, x, a.threshold)
            print(f"| {run_id} | {run.exp_key} | {i} | {x[0]:.1f} | {m['duty']:.3f} | {m['first_s']:.0f} | "
                  f"{m['entries']:.0f} | {m['period_s']:.1f} | {m['late_min']:.1f}-{m['late_max']:.1f} "
                  f"({m['late_mean']:.1f}) |")
    store.dispose()


if __name__ == "__main__":
    main()
