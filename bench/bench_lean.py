"""LeanSAC against plain SB3 SAC: training steps/s on the same env and hyperparameters, one thread.

Both learn ``--timesteps`` steps of experiment 1 with the paper's SAC preset (after 1000 learning
starts every step is a gradient update), timed in ABBA order in the same run. Issue 7's target for
the lean single-run trainer: >= 1.5 x.

    python bench/bench_lean.py [--timesteps 3000] [--repeats 4]
"""

from __future__ import annotations

import argparse

import _util

from capctl.agents import experts  # noqa: E402

TARGET = 1.5


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=4)
    args = ap.parse_args(argv)
    print(_util.machine_line())
    spec, algo = _util.exp1_sac()

    def plain() -> None:
        experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000).learn(args.timesteps)

    def lean() -> None:
        experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000,
                            trainer="lean").learn(args.timesteps)

    times = _util.abba({"plain": plain, "lean": lean}, args.repeats)
    _util.report_pair("LeanSAC training", times, args.timesteps, TARGET)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
