"""LeanDDPG against SB3's own DDPG: training steps/s of the paper's DDPG ablation expert, one thread.

Both are ``capctl.agents.experts.build_model`` DDPG experts of experiment 2 (the first experiment of
the paper's Appendix C) with the matrix's DDPG preset (400-300 networks, batch 64, Gaussian action
noise), the same seed and buffer: ``sb3`` is SB3 2.2.1's ``DDPG`` (what every DDPG expert trained
with before session 20), ``lean`` is :class:`capctl.agents.lean_ddpg.LeanDDPG` (SB3's DDPG bit for
bit, ``tests/test_lean_ddpg.py``; the DDPG experts' default since). Target: >= 1.3 x, the gain that
pays for a trainer of its own (the Appendix C ablation is nine experts of 600k steps at the quick
profile, the largest single item of the campaign's phase 2).

    python bench/bench_lean_ddpg.py [--timesteps 6000] [--round 500]

Interleaved, as ``bench_gail_lean.py --interleave``: both models are built once and learn their
first 1000 steps (learning starts, no updates), then train ``--round`` steps each in turn, the order
swapped every cycle (A B, B A, ...), each round's CPU time (``time.process_time``, one torch thread)
added to its model's. On a shared VM whose speed drifts over tens of seconds, whole trainings timed
one after the other compare different speeds of the machine; rounds of a few seconds, interleaved,
see the same drift. Printed: each model's steps/s over its rounds, the ratio of the totals against
the target, and the spread of the per-cycle ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _util

from capctl.agents import experts  # noqa: E402
from capctl.config import load_matrix  # noqa: E402

TARGET = 1.3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=6000, help="timed steps per model, after learning starts")
    ap.add_argument("--round", type=int, default=500, help="steps per round")
    args = ap.parse_args(argv)
    print(_util.machine_line())
    m = load_matrix(_util.REPO_ROOT / "experiments.toml")
    spec, algo = m.env_spec("2"), m.algorithm("ddpg")
    models = {t: experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000, trainer=t)
              for t in ("sb3", "lean")}
    _util.limit_torch_threads()
    for model in models.values():
        model.learn(algo.learning_starts)
    cpu = dict.fromkeys(models, 0.0)
    cycles = max(1, args.timesteps // args.round)
    ratios = []
    for c in range(cycles):
        order = list(models) if c % 2 == 0 else list(reversed(models))
        spent = {}
        for name in order:
            t0 = time.process_time()
            models[name].learn(args.round, reset_num_timesteps=False)
            spent[name] = time.process_time() - t0
            cpu[name] += spent[name]
        ratios.append(spent["sb3"] / spent["lean"])
    steps = cycles * args.round
    rate = {k: steps / v for k, v in cpu.items()}
    ratio = cpu["sb3"] / cpu["lean"]
    print(f"SB3 DDPG {rate['sb3']:,.0f} steps/s, LeanDDPG {rate['lean']:,.0f} steps/s (CPU time, {steps} steps "
          f"each in {cycles} interleaved rounds)")
    print(f"per-cycle ratios: median {statistics.median(ratios):.3f}, min {min(ratios):.3f}, max {max(ratios):.3f}")
    print(f"LeanDDPG vs SB3 DDPG: ratio {ratio:.3f} (target >= {TARGET}): {'PASS' if ratio >= TARGET else 'FAIL'}",
          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
