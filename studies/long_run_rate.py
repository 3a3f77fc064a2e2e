"""Long-run training rates from checkpoint times: steps/s of real runs, experts beside learners.

    python studies/long_run_rate.py --results DIR RUN [RUN ...]      # e.g. 2 3 22 23
    python studies/long_run_rate.py --results DIR --after 200000 --all

A run's rate between two consecutive checkpoints is (step difference) / (time between their
``created_at``). Intervals that span a stop and a resume (longer than 3 x the run's median
interval) are left out, so a run resumed in a later session is measured on its training time
only. Printed per run: its kind, trainer, the median rate over the intervals that start at or
after ``--after`` steps (long-run: the replay buffer full, the networks large in their Adam state),
the min-max of those rates, and how many intervals. Runs of one lockstep process each report
their own rate; their sum is the process's.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from capctl.store import queries, repo
from capctl.store.db import Store, default_db_url


def kept_intervals(points: list[tuple[int, float]]) -> list[tuple[int, int, float]]:
    """(start step, steps, seconds) between consecutive ``(step, time in s)`` points (sorted by
    step) that trained: those longer than 3 x the median interval span a stop and a resume and are
    left out. ``campaign_cost.py`` counts its training time with the same rule."""
    out = [(a[0], b[0] - a[0], b[1] - a[1]) for a, b in zip(points, points[1:]) if b[0] > a[0] and b[1] > a[1]]
    if not out:
        return []
    typical = statistics.median(dt for _, _, dt in out)
    return [(s, n, dt) for s, n, dt in out if dt <= 3 * typical]


def intervals(store: Store, run_id: int) -> list[tuple[int, float]]:
    """(start step, steps/s) of each interval between consecutive points of a run's clock (its
    recorded clock, which a bundle carries, else its checkpoints' times)."""
    return [(s, n / dt) for s, n, dt in kept_intervals(queries.run_clock(store, run_id))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--db", default=None)
    ap.add_argument("--after", type=int, default=200_000, help="long run: intervals from this step on")
    ap.add_argument("--all", action="store_true", help="every expert and learner run")
    ap.add_argument("runs", nargs="*", type=int)
    a = ap.parse_args()
    store = Store(a.db or default_db_url(a.results), results_dir=a.results, create=False)
    ids = a.runs or ([r.id for r in repo.list_runs(store) if r.kind in ("expert", "learner")] if a.all else [])
    print(f"| run | kind | exp | trainer | steps/s from {a.after:,} (median) | min-max | intervals |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for rid in ids:
        run = repo.get_run(store, rid)
        rates = [r for s, r in intervals(store, rid) if s >= a.after]
        trainer = run.config.get("trainer", "sb3")
        exp = run.config.get("experiment", "?")
        if not rates:
            print(f"| {rid} | {run.kind} | {exp} | {trainer} | - | - | 0 |")
            continue
        print(f"| {rid} | {run.kind} | {exp} | {trainer} | {statistics.median(rates):.0f} | "
              f"{min(rates):.0f}-{max(rates):.0f} | {len(rates)} |")
    store.dispose()


if __name__ == "__main__":
    main()
