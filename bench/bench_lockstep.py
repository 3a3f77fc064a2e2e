"""Lockstep SAC against plain SB3 SAC: per-run training steps/s over N, and peak memory per run.

Throughput: for each N, N runs of experiment 1 (seeds 0..N-1, the paper's SAC preset, one torch
thread) learn ``--timesteps`` steps each in lockstep, and one plain SB3 ``SAC.learn`` run learns
the same steps; the two are timed in alternating order in the same run (AB, BA, ...). Per-run
steps/s of lockstep = N x steps / time. Issue 7's target: >= 2.5 x plain SB3 at N = 8.

``--ftz-baseline``: each repeat also times plain SB3 with denormals flushed for its whole run (the
lockstep update flushes them, ``capctl.agents.lean_sac.denormals_flushed``); the ratio against it
is the part of the speed-up that is not the flush (reported, no target).

Memory (``--memory``): peak RSS of one process training N runs in lockstep, divided by N, against
the peak RSS of one process training one plain SB3 run (each in a fresh subprocess, the paper's
replay buffer of 1e6, ``--timesteps`` steps).

    python bench/bench_lockstep.py [--n 1,2,4,8,16] [--timesteps 3000] [--repeats 1] [--ftz-baseline]
    python bench/bench_lockstep.py --memory [--n 8]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys

import _util

from capctl.agents import experts  # noqa: E402
from capctl.agents.lean_sac import denormals_flushed  # noqa: E402
from capctl.agents.lockstep import LockstepSAC, capture_rng  # noqa: E402

TARGET_N8 = 2.5


def plain(spec, algo, steps: int, buffer: int) -> None:
    experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=buffer).learn(steps)


def lockstep(spec, algo, steps: int, n: int, buffer: int) -> None:
    models, rngs = [], []
    for s in range(n):
        models.append(experts.build_model(algo, experts.make_env(spec), seed=s, buffer_size=buffer, trainer="lean"))
        rngs.append(capture_rng())
    LockstepSAC(models, [steps] * n, rngs).learn()


def child(mode: str, n: int, steps: int) -> None:
    spec, algo = _util.exp1_sac()
    if mode == "single":
        plain(spec, algo, steps, 1_000_000)
    else:
        lockstep(spec, algo, steps, n, 1_000_000)
    print(json.dumps({"maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def memory(ns: list[int], steps: int) -> None:
    def run(mode: str, n: int) -> float:
        out = subprocess.run([sys.executable, __file__, "--child", mode, "--n", str(n), "--timesteps", str(steps)],
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])["maxrss_mib"]

    single = run("single", 1)
    print(f"one plain SB3 run per process: peak RSS {single:.0f} MiB")
    for n in ns:
        total = run("lockstep", n)
        print(f"lockstep N={n}: peak RSS {total:.0f} MiB in all, {total / n:.0f} MiB per run; "
              f"a process per run: {single:.0f} MiB per run, ratio {single / (total / n):.2f} x less per run",
              flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="1,2,4,8,16")
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--buffer", type=int, default=100_000)
    ap.add_argument("--memory", action="store_true")
    ap.add_argument("--ftz-baseline", action="store_true", help="also time plain SB3 with denormals flushed")
    ap.add_argument("--child", choices=("single", "lockstep"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    ns = [int(x) for x in args.n.split(",")]
    if args.child:
        child(args.child, ns[0], args.timesteps)
        return 0
    print(_util.machine_line())
    if args.memory:
        memory(ns, args.timesteps)
        return 0
    spec, algo = _util.exp1_sac()
    rows = []
    for n in ns:
        t_plain, t_lock, t_ftz = [], [], []
        for r in range(args.repeats * 2):
            first_plain = r % 2 == 0
            for which in ("plain", "lock") if first_plain else ("lock", "plain"):
                if which == "plain":
                    t_plain.append(_util.time_once(lambda: plain(spec, algo, args.timesteps, args.buffer)))
                else:
                    t_lock.append(_util.time_once(lambda n=n: lockstep(spec, algo, args.timesteps, n, args.buffer)))
            if args.ftz_baseline:
                with denormals_flushed():
                    t_ftz.append(_util.time_once(lambda: plain(spec, algo, args.timesteps, args.buffer)))
        import statistics

        sp = args.timesteps / statistics.median(t_plain)
        sl = n * args.timesteps / statistics.median(t_lock)
        # each plain run against the lockstep run next to it (same repeat): the spread is the noise
        pairs = [n * tp / tl for tp, tl in zip(t_plain, t_lock)]
        print(f"  N={n}: plain SB3 " + ", ".join(f"{args.timesteps / t:.0f}" for t in t_plain)
              + " steps/s; lockstep per run " + ", ".join(f"{n * args.timesteps / t:.0f}" for t in t_lock)
              + "; ratio per pair " + ", ".join(f"{r:.2f}" for r in pairs), flush=True)
        if t_ftz:
            sf = args.timesteps / statistics.median(t_ftz)
            print(f"  N={n}: plain SB3 with denormals flushed " + ", ".join(f"{args.timesteps / t:.0f}" for t in t_ftz)
                  + f" steps/s; lockstep per run vs it (no target): ratio {sl / sf:.3f}", flush=True)
        rows.append((n, sp, sl))
        if n == 8:
            _util.result_line("lockstep N= 8 per run vs plain SB3", sl, sp, TARGET_N8)
        else:
            print(f"lockstep N={n:2d} per run vs plain SB3: {sl:,.0f} steps/s vs baseline {sp:,.0f} steps/s, "
                  f"ratio {sl / sp:.3f}", flush=True)
    print("\n| N | plain SB3 steps/s | lockstep steps/s per run | ratio |\n| ---: | ---: | ---: | ---: |")
    for n, sp, sl in rows:
        print(f"| {n} | {sp:.0f} | {sl:.0f} | {sl / sp:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
