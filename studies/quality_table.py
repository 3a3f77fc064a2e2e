"""Issue 7's learning-quality table: every finished expert of experiment 1 at one budget of one
profile, by trainer (sb3, lean, lockstep) and seed: its duty cycle at checkpoints (by default the
``val_300s/*`` scores a ``best_validation`` profile records while training), the step it hands on,
its evaluation over T (``capctl evaluate --run ID``) and that of its final weights (``capctl evaluate
--run ID --step LAST``, for runs that select a checkpoint); then, per trainer, how many seeds learn
(duty >= 0.9 over T) and the mean +- sample std of duty and RMS, and each trainer against SB3's
own (Welch's t-test on the duty over T, ``scipy.stats.ttest_ind(equal_var=False)``).

    python studies/quality_table.py [--db sqlite:///results/capctl.db] [--experiments experiments.toml]
                                    [--profile quick] [--timesteps 600000]
    python studies/quality_table.py --timesteps 100000 --every 25000 --curve eval_300s   # session 2's table

Markdown on stdout, for ``docs/learning.md``. Runs without an evaluation over T are listed with
the command that makes it.
"""

from __future__ import annotations

import argparse
import statistics

from scipy import stats

from capctl.config import load_matrix
from capctl.report.tables import EXPERT, Catalog
from capctl.store import queries, repo
from capctl.store.db import Store

LEARNED = 0.9  # duty cycle over T from which a seed counts as having learned the task


def _trainer(r: queries.RunRow) -> str:
    return r.config.get("trainer") or "sb3"  # sb3 runs record no trainer (their config predates the choice)


def _sd(x: list[float]) -> float:
    return statistics.stdev(x) if len(x) > 1 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="sqlite:///results/capctl.db")
    ap.add_argument("--experiments", default="experiments.toml")
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--timesteps", type=int, default=600_000, help="the runs' budget (total_timesteps)")
    ap.add_argument("--every", type=int, default=100_000, help="a column every this many steps")
    ap.add_argument("--curve", default="val_300s", help="the per-checkpoint scores: val_300s (recorded while "
                    "training) or eval_300s (`capctl evaluate --run ID --checkpoints`)")
    args = ap.parse_args()
    st = Store(args.db, create=False)
    cat = Catalog(st, load_matrix(args.experiments))  # the reports' selection: SAC experts, evaluations at T
    runs = [r for r in cat.candidates(EXPERT, "1", args.profile)
            if r.status == "finished" and r.config.get("total_timesteps") == args.timesteps]
    steps = list(range(args.every, args.timesteps + 1, args.every))
    duty_key = f"{args.curve}/duty_cycle"
    print("| trainer | seed | run | " + " | ".join(f"{args.curve} {s // 1000}k" for s in steps)
          + " | handed-on step | over T: duty / RMS | final weights over T: duty / RMS |")
    print("| --- | ---: | ---: |" + " ---: |" * (len(steps) + 3))
    by_trainer: dict[str, list[tuple[float, float]]] = {}
    missing = []
    missing_final: list[queries.RunRow] = []
    for r in sorted(runs, key=lambda r: (_trainer(r), r.seed, r.id)):
        curve = {(step, name): v for step, name, v in repo.metrics_of(st, r.id)}
        cells = [f"{curve[(s, duty_key)]:.3f}" if (s, duty_key) in curve else "" for s in steps]
        sel = [v for (s, name), v in curve.items() if name == "select/selected_step"]
        cells.append(f"{int(sel[-1]):,}" if sel else "final")
        ev = cat.evaluation_at_t(r)  # the newest finished evaluation at the run's own T
        if ev is not None:
            m = cat.means[ev.id].means
            cells.append(f"{m['duty cycle']:.3f} / {m['RMS']:.2f}")
            by_trainer.setdefault(_trainer(r), []).append((m["duty cycle"], m["RMS"]))
        else:
            cells.append("")
            missing.append(r.id)
        fin = cat.evaluation_at_t(r, step=r.timesteps_done)  # the final weights (capctl evaluate --step)
        if fin is not None:
            m = cat.means[fin.id].means
            cells.append(f"{m['duty cycle']:.3f} / {m['RMS']:.2f}")
        else:
            cells.append("")
            if sel:
                missing_final.append(r)
        print(f"| {_trainer(r)} | {r.seed} | {r.id} | " + " | ".join(cells) + " |")
    print()
    for t, vals in sorted(by_trainer.items()):
        duty, rms = [v[0] for v in vals], [v[1] for v in vals]
        print(f"- {t}: {sum(d >= LEARNED for d in duty)} of {len(duty)} seeds learn (duty >= {LEARNED} over T); "
              f"duty {statistics.mean(duty):.3f} +- {_sd(duty):.3f}, RMS {statistics.mean(rms):.2f} +- "
              f"{_sd(rms):.2f} deg (n = {len(duty)})")
    base = by_trainer.get("sb3", [])
    for t, vals in sorted(by_trainer.items()):
        if t == "sb3" or len(vals) < 2 or len(base) < 2:
            continue
        res = stats.ttest_ind([v[0] for v in vals], [v[0] for v in base], equal_var=False)
        print(f"- {t} against sb3, duty over T: Welch t = {res.statistic:.2f}, p = {res.pvalue:.2f}")
    for run_id in missing:
        print(f"- run {run_id}: no evaluation over T yet: `capctl evaluate --run {run_id}`")
    for r in missing_final:
        print(f"- run {r.id}: its final weights not evaluated over T: "
              f"`capctl evaluate --run {r.id} --step {r.timesteps_done}`")


if __name__ == "__main__":
    main()
