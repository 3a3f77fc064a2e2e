"""Aggregate training throughput of the queue: 2 local workers on 2 cores against 1 worker.

The same jobs (``--jobs`` SAC expert trainings of ``--timesteps`` steps each, experiment 1, the
paper's hyperparameters, one torch thread per job) are queued in two fresh databases; one is
drained by ``capctl run --workers 1``, the other by ``--workers 2``, one after the other in this
run. Aggregate steps/s = all jobs' steps / wall time of the ``capctl run``. Target: >= 1.8 x.

It also prints the projection of the paper profile's wall time (the expert budgets of
experiments.toml, about 45 M SAC steps) on 1, 2 and 64 cores from the measured per-worker rate.

    python bench/bench_workers.py [--jobs 4] [--timesteps 2500]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _util

from capctl import queue  # noqa: E402
from capctl.config import load_matrix  # noqa: E402
from capctl.store.db import Store  # noqa: E402

TARGET = 1.8


def drain(workers: int, jobs: int, timesteps: int) -> float:
    results = Path(tempfile.mkdtemp(prefix=f"capctl-bench-w{workers}-"))
    st = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    for i in range(jobs):
        queue.add_job(st, "expert", "1", f"bench {i}", {"exp": "1", "algo": "sac", "reward": None, "seed": i,
                                                         "profile": "quick", "timesteps": timesteps})
    st.dispose()
    env = {**os.environ, "CAPCTL_RESULTS": str(results)}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "capctl", "run", "--workers", str(workers)], cwd=_util.REPO_ROOT,
                   env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    st = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    done = [j for j in queue.jobs(st) if j.status == "done"]
    assert len(done) == jobs, f"only {len(done)} of {jobs} jobs finished"
    return wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=4)
    ap.add_argument("--timesteps", type=int, default=2500)
    args = ap.parse_args(argv)
    print(_util.machine_line())
    total = args.jobs * args.timesteps
    w1 = drain(1, args.jobs, args.timesteps)
    w2 = drain(2, args.jobs, args.timesteps)
    r1, r2 = total / w1, total / w2
    print(f"  1 worker : {w1:6.1f} s for {args.jobs} x {args.timesteps} steps = {r1:,.0f} steps/s")
    print(f"  2 workers: {w2:6.1f} s for {args.jobs} x {args.timesteps} steps = {r2:,.0f} steps/s")
    _util.result_line("aggregate training, 2 workers on 2 cores", r2, r1, TARGET)
    m = load_matrix(_util.REPO_ROOT / "experiments.toml")
    paper = sum(e.timesteps for e in m.experiments if e.is_default_variant)
    per_worker = r2 / 2
    print(f"paper profile: {paper:,} expert steps (the 14 experiments, one seed, no ablations)")
    for cores in (1, 2, 64):
        rate = r1 if cores == 1 else per_worker * cores
        print(f"  {cores:3d} cores: {paper / rate / 3600:8.1f} h at {rate:,.0f} steps/s "
              f"({'measured' if cores <= 2 else 'projected from the measured per-worker rate'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
