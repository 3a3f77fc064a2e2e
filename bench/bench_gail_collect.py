"""GAIL-SAC learners without the collection-time GAIL reward against with it: per-run steps/s, one thread.

A SAC generator relabels every batch it samples with the discriminator of the moment, so the GAIL
reward that imitation's ``RewardVecEnvWrapper`` computes at every environment step (one reward-net
pass each) and SAC's buffer stores is never read. Since session 14 ``build_gail`` does not compute
it for SAC (``capctl.agents.gail.not_computed``); the baseline puts imitation's own wiring back
(``venv_wrapped.reward_fn`` = the processed GAIL reward). Both train the same (tested bit for bit in
``tests/test_gail_trainers.py``); this measures what the skipped pass was worth.

Measured: N learners of experiment 1 (seeds 0..N-1) in :class:`~capctl.agents.gail_lockstep.LockstepGAIL`
for ``--timesteps`` generator steps each, both ways, in alternating order (AB, BA, ...), in CPU time
of the process (the learners' construction not timed). Target: >= 1.03 (the pass was ~5 % of a
lockstep learner's profile).

    python bench/bench_gail_collect.py [--n 2] [--timesteps 3000] [--pairs 3] [--learning-starts 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

import _util
from bench_gail_lean import learner, setup

from capctl.agents.gail import ProcessedReward  # noqa: E402
from capctl.agents.gail_lockstep import LockstepGAIL  # noqa: E402
from capctl.agents.lockstep import capture_rng  # noqa: E402

TARGET = 1.03


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--learning-starts", type=int, default=200)
    ap.add_argument("--round", type=int, default=1000, help="gen_train_timesteps per GAIL round")
    args = ap.parse_args(argv)
    print(_util.machine_line())
    spec, algo, cfg, demos, tmp = setup(args.round)
    steps = args.timesteps - args.timesteps % args.round

    def train(computed: bool) -> float:
        gs, rngs = [], []
        for s in range(args.n):
            g = learner(spec, algo, cfg, demos, tmp, seed=s, steps=steps, trainer="lean", buffer=100_000,
                        learning_starts=args.learning_starts)
            if computed:  # imitation's wiring: the processed GAIL reward at every step
                g.trainer.venv_wrapped.reward_fn = ProcessedReward(g.trainer.reward_train)
            rngs.append(capture_rng())
            gs.append(g)
        c0 = time.process_time()
        LockstepGAIL(gs, [steps] * args.n, rngs).learn()
        return time.process_time() - c0

    cpu: dict[bool, list[float]] = {True: [], False: []}
    for r in range(args.pairs):
        for computed in (True, False) if r % 2 == 0 else (False, True):
            cpu[computed].append(train(computed))
    print("  CPU s per repeat, computed: " + " ".join(f"{t:.1f}" for t in cpu[True])
          + "; not computed: " + " ".join(f"{t:.1f}" for t in cpu[False]))
    print("  ratio per pair: " + ", ".join(f"{a / b:.3f}" for a, b in zip(cpu[True], cpu[False])))
    rate = {c: args.n * steps / statistics.median(v) for c, v in cpu.items()}
    _util.result_line(f"lockstep learners N={args.n} per run, collection-time reward not computed vs computed "
                      "(CPU time)", rate[False], rate[True], TARGET)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
