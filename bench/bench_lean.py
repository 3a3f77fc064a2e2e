"""LeanSAC against plain SB3 SAC: training steps/s on the same env and hyperparameters, one thread.

Both learn ``--timesteps`` steps of experiment 1 with the paper's SAC preset (after 1000 learning
starts every step is a gradient update), timed in ABBA order in the same run. Issue 7's target for
the lean single-run trainer: >= 1.5 x.

    python bench/bench_lean.py [--timesteps 3000] [--repeats 4] [--ftz-baseline]

``--ftz-baseline`` also times plain SB3 with denormals flushed to zero for its whole run (LeanSAC
flushes them during its update, ``capctl.agents.lean_sac.denormals_flushed``): the ratio against
it is the part of the speed-up that is not the flush (reported, no target). The three then run in
rotated order.
"""

from __future__ import annotations

import argparse
import statistics

import _util

from capctl.agents import experts  # noqa: E402

TARGET = 1.5


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--ftz-baseline", action="store_true", help="also time plain SB3 with denormals flushed")
    args = ap.parse_args(argv)
    print(_util.machine_line())
    spec, algo = _util.exp1_sac()

    def plain() -> None:
        experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000).learn(args.timesteps)

    def lean() -> None:
        experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000,
                            trainer="lean").learn(args.timesteps)

    def plain_ftz() -> None:
        with _util.denormals_flushed_process():
            plain()

    if not args.ftz_baseline:
        times = _util.abba({"plain": plain, "lean": lean}, args.repeats)
        _util.report_pair("LeanSAC training", times, args.timesteps, TARGET)
        return 0
    times = _util.rotated({"plain": plain, "lean": lean, "plain_ftz": plain_ftz}, args.repeats)
    _util.report_pair("LeanSAC training", {k: times[k] for k in ("plain", "lean")}, args.timesteps, TARGET)
    print("  plain_ftz per repeat (s): " + " ".join(f"{t:.2f}" for t in times["plain_ftz"]))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"LeanSAC vs plain SB3 with denormals flushed (no target): {args.timesteps / med['lean']:,.0f} vs "
          f"{args.timesteps / med['plain_ftz']:,.0f} steps/s, ratio {med['plain_ftz'] / med['lean']:.3f}; "
          f"the flush alone gives plain SB3 {med['plain'] / med['plain_ftz']:.3f} x", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
