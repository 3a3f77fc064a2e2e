"""What the campaign cost, per phase, from the results database's own timestamps.

    python studies/campaign_cost.py --results DIR [--results DIR ...] [--shipped results/quick]

The times are each training's clock (``capctl.store.queries.run_clock``): since session 22 every
expert and learner records it at each checkpoint and at its end, as metrics that a bundle carries,
so a bundle can be costed by itself (``--results results/quick``). Runs trained before then have
only their checkpoints' times, which a bundle leaves out: they are read from the working databases
that trained them (``--results``, any number: a run found in several is counted once, by its
identity, from the one that trained it furthest, a recorded clock first); ``--shipped`` counts only
the runs that are in that bundle.

A run's phase is read from its typed spec (issue 18's phases): phase 2 is an ablation (a DDPG or
previous-reward expert, a PPO learner, a learner of a smaller expert buffer), phase 3 a seed other
than 0, phase 1 the rest; an evaluation or rollout takes the phase of the run it reads (a PD
evaluation is phase 1).

Training time of an expert or learner: its recorded training seconds (``clock/train_s``) where it
has them; else the sum of the intervals between its consecutive checkpoints, except those that
span a stop and a resume (longer than 3 x the run's median interval, as ``long_run_rate.py``),
whose steps are counted at the run's median rate instead.
Core time: each interval divided by the number of runs of one lockstep process: the runs of a
lockstep group share one core. Since session 26 each checkpoint's clock records that number
(``clock/peers``, ``capctl.store.queries.CLOCK_PEERS``); before, it is read from the runs that
checkpoint the same step at the same moment (within ``--together`` s), which also counts two
processes started together as one group (session 26's two learners, one per worker, 35 s apart at
286k; session 25's two learner trios, started together at 13:04 and at 26k and 52k within 4 s of
each other, read as one group of 5 of the bundle's runs): the rates table marks such a size
"(inferred)", and the core time of those intervals is under-counted.
The steps before a run's first checkpoint are counted at its median rate too. Evaluations and
rollouts count ``ended_at - started_at``, one core each. Wall hours: how long any of a phase's
runs was in flight (the union of its trainings' kept intervals and its evaluations' and rollouts'
spans), the hours of the machine's calendar the phase took, whatever ran beside it. "Of them
timed" counts the runs whose time is known: an expert or learner that none of the databases holds
a clock of (trained on a machine whose working database is gone) counts 0 hours, so the hours are a lower bound. Every
process ran on one torch thread, one process per core, so core time is what the campaign took from
the machine; while the machine was shared (other work on the same cores) a run's rate, and so its core time, is worse
than the machine alone would give.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from datetime import UTC
from pathlib import Path

from long_run_rate import kept_intervals

from capctl.runs.specs import spec_of
from capctl.store import queries, repo
from capctl.store.db import Store, default_db_url

TRAINED = ("expert", "learner")


def phase_of(run, by_id) -> int:
    """1, 2 or 3 (see the module's text)."""
    spec = spec_of(run.kind, run.config)
    if run.kind in ("evaluation", "rollout"):
        parent = getattr(spec, "policy_run", None) or getattr(spec, "expert_run", None)
        return phase_of(by_id[parent], by_id) if parent in by_id else 1
    if run.kind == "expert":
        ablation = spec.algo.name != "sac" or spec.reward != "refined"
    else:
        ablation = getattr(spec, "learner", "sac") != "sac" or getattr(spec, "expert_buffer", None) is not None
    if ablation:
        return 2
    return 3 if spec.seed else 1


def checkpoints(store: Store, runs) -> dict[int, list[tuple[int, float]]]:
    """run id -> [(step, unix time)] of its clock (``capctl.store.queries.run_clock``: the recorded
    clock, which a bundle carries, else its checkpoints' times), by step."""
    return {r.id: queries.run_clock(store, r.id) for r in runs}


def group_sizes(cks: dict[int, list[tuple[int, float]]], together_s: float) -> dict[tuple[int, int], int]:
    """(run, step) -> how many runs saved a checkpoint of that step within ``together_s`` of it."""
    by_step = defaultdict(list)
    for rid, lst in cks.items():
        for step, t in lst:
            by_step[step].append((t, rid))
    out = {}
    for step, lst in by_step.items():
        for t, rid in lst:
            out[rid, step] = sum(1 for u, _ in lst if abs(u - t) <= together_s)
    return out


PARENTS = ("expert_run", "rollout_run", "policy_run")


def identity(run, by_id) -> str:
    """What a run is in any database: its config, with each run it reads replaced by that run's
    identity (run ids differ between databases; a bundle's import renumbers them)."""
    cfg = dict(run.config)
    for k in PARENTS:
        if cfg.get(k) in by_id:
            cfg[k] = identity(by_id[cfg[k]], by_id)
    return json.dumps([run.kind, run.seed, cfg], sort_keys=True)


def training_cost(run, lst, sizes, train_s: float | None = None) -> tuple[float, float, float | None]:
    """(training seconds, core seconds, median steps/s) of an expert or learner run; ``sizes``:
    checkpoint step -> runs of its lockstep process; ``train_s``: its recorded training seconds
    (``capctl.store.queries.train_seconds``), which then stand for the training time instead of
    the intervals and the median rate (the core share still comes from the intervals)."""
    kept = kept_intervals(lst)
    if not kept:
        return (train_s or 0.0), (train_s or 0.0), None
    rate = statistics.median(n / dt for _, n, dt in kept)
    wall = sum(dt for _, _, dt in kept)
    core = sum(dt / sizes.get(s + n, 1) for s, n, dt in kept)
    share = core / wall if wall else 1.0
    if train_s is not None:
        return train_s, train_s * share, rate
    # steps not inside a kept interval (before the first checkpoint, across a stop) at the median rate
    missing = (run.timesteps_done or 0) - sum(n for _, n, _ in kept)
    extra = max(missing, 0) / rate
    return wall + extra, core + extra * share, rate


def spans(lst: list[tuple[int, float]]) -> list[tuple[float, float]]:
    """(start, end) unix seconds of a training's kept intervals (``kept_intervals``' rule)."""
    at = dict(lst)
    return [(at[s], at[s] + dt) for s, _, dt in kept_intervals(lst)]


def _unix(t) -> float:
    """Unix seconds of a stored time (stored naive, in UTC, as ``queries.run_clock`` reads them)."""
    return (t.replace(tzinfo=UTC) if t.tzinfo is None else t).timestamp()


def union_seconds(intervals: list[tuple[float, float]]) -> float:
    """The length of the union of (start, end) intervals."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, action="append", help="a working results directory (repeat)")
    ap.add_argument("--shipped", type=Path, default=None, help="count only the runs of this bundle")
    ap.add_argument("--together", type=float, default=60.0,
                    help="checkpoints of one step this close (s) are one lockstep process's")
    ap.add_argument("--finished", action="store_true", help="finished runs only")
    a = ap.parse_args()
    shipped = None
    if a.shipped is not None:
        st = Store(default_db_url(a.shipped), results_dir=a.shipped, create=False)
        ship = {r.id: r for r in repo.list_runs(st)}
        shipped = {identity(r, ship) for r in ship.values()}
        st.dispose()
    # identity -> (run, its database's runs by id, its clock, group sizes, train_s, sizes recorded)
    best: dict[str, tuple] = {}
    for d in a.results or [Path("results")]:
        store = Store(default_db_url(d), results_dir=d, create=False)
        by_id = {r.id: r for r in repo.list_runs(store)}
        runs = [r for r in by_id.values() if not a.finished or r.status == "finished"]
        cks = checkpoints(store, [r for r in by_id.values() if r.kind in TRAINED])
        secs = {r.id: queries.train_seconds(store, r.id) for r in by_id.values() if r.kind in TRAINED}
        peers = {r.id: dict(zip(*queries.metric_series(store, r.id, queries.CLOCK_PEERS)))
                 for r in by_id.values() if r.kind in TRAINED}
        store.dispose()
        # lockstep groups within one database (the runs of one process share it), over all its runs
        sizes = group_sizes(cks, a.together)
        for r in runs:
            key = identity(r, by_id)
            if shipped is not None and key not in shipped:
                continue
            furthest = ((r.timesteps_done or 0), secs.get(r.id) is not None)
            if key not in best or furthest > ((best[key][0].timesteps_done or 0), best[key][4] is not None):
                lst = cks.get(r.id, [])
                # a group's size as its process recorded it (since session 26), else as the
                # checkpoints that fall together suggest
                best[key] = (r, by_id, lst, {s: int(peers[r.id].get(s, sizes.get((r.id, s), 1))) for s, _ in lst},
                             secs.get(r.id), bool(peers.get(r.id)))

    rows = defaultdict(lambda: {"runs": 0, "timed": 0, "steps": 0, "wall": 0.0, "core": 0.0})
    rates = defaultdict(list)
    in_flight = defaultdict(list)  # phase -> (start, end) of its runs' work
    for r, by_id, lst, own, train_s, recorded in best.values():
        ph = phase_of(r, by_id)
        row = rows[ph, r.kind]
        row["runs"] += 1
        if r.kind in TRAINED:
            in_flight[ph] += spans(lst)
            wall, core, rate = training_cost(r, lst, own, train_s)
            row["steps"] += r.timesteps_done or 0
            if rate is not None:
                trainer = r.config.get("trainer", "sb3")
                n = max(own.values(), default=1)
                rates[r.kind, trainer, n, recorded or n == 1].append(rate)
        else:
            wall = core = (r.ended_at - r.started_at).total_seconds() if r.ended_at and r.started_at else 0.0
            if wall > 0:
                in_flight[ph].append((_unix(r.started_at), _unix(r.ended_at)))
        row["wall"] += wall
        row["core"] += core
        row["timed"] += wall > 0 or r.kind not in TRAINED  # a run no database holds a clock of counts 0 h

    print("| phase | kind | runs | of them timed | steps trained | run hours | core-hours | wall hours |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for ph in sorted({p for p, _ in rows}):
        tot = {"runs": 0, "timed": 0, "steps": 0, "wall": 0.0, "core": 0.0}
        for kind in ("expert", "learner", "rollout", "evaluation"):
            row = rows.get((ph, kind))
            if not row:
                continue
            for k in tot:
                tot[k] += row[k]
            print(f"| {ph} | {kind} | {row['runs']} | {row['timed']} | {row['steps']:,} | {row['wall'] / 3600:.1f} | "
                  f"{row['core'] / 3600:.1f} | |")
        print(f"| {ph} | **all** | {tot['runs']} | {tot['timed']} | {tot['steps']:,} | {tot['wall'] / 3600:.1f} | "
              f"**{tot['core'] / 3600:.1f}** | {union_seconds(in_flight[ph]) / 3600:.1f} |")
    print()
    print("| kind | trainer | runs per process (most seen) | runs | steps/s per run (median of run medians) | range |")
    print("| --- | --- | ---: | ---: | ---: | --- |")
    for (kind, trainer, n, recorded), lst in sorted(rates.items()):
        per = f"{n}" if recorded else f"{n} (inferred)"
        print(f"| {kind} | {trainer} | {per} | {len(lst)} | {statistics.median(lst):.0f} | "
              f"{min(lst):.0f}-{max(lst):.0f} |")


if __name__ == "__main__":
    main()
