"""GAIL-SAC learners in lockstep against today's SB3 learner: per-run training steps/s over N, one thread.

For each N: N learners of experiment 1 (seeds 0..N-1, built by ``capctl.agents.imitate.build_gail``
as ``bench_gail_lean.py`` builds them) play ``--timesteps`` generator steps each in
:class:`~capctl.agents.gail_lockstep.LockstepGAIL`, and one SB3 learner (``trainer="sb3"``, what every
learner trained with before issue 19) plays the same steps; the two are timed in alternating order in
the same run (AB, BA, ...). Per-run steps/s of lockstep = N x steps / time (building the learners
included, as for the baseline). Issue 19's target: >= 2.5 x at N = 8.

``--lean-baseline`` also times one lean learner (``trainer="lean"``, the single-run default) per
repeat: lockstep against it is reported, no target.

``--sb3adam`` (session 23) times ``lockstep-sb3adam``: the N learners' generators are
``lean-sb3adam`` ones (SB3's per-tensor Adam, which the stack keeps), and the baseline is one
``lean-sb3adam`` learner alone, the campaign's learner: what a worker's ``--lockstep N`` gains on
phase 3's learners. Target: >= 1.3 x per run at N = 3 (what would take phase 3's learners, most of
its hours, from ~30 core-hours to ~23).

Each lockstep run also reports where its time went beside the stacked update: the relabeling of
every sampled batch by each learner's own discriminator (``LearnerSAC.batch_rewards``) and the
discriminators' rounds (``GailLearner.train_discriminator``), which stay one per learner.

Timed in wall clock and in CPU time of the process, both printed (see ``bench_gail_lean.py``: on a
machine whose cores are busy with other trainings, read the CPU-time ratio).

    python bench/bench_gail_lockstep.py [--n 4,8] [--timesteps 3000] [--pairs 2] [--lean-baseline]
                                        [--learning-starts 1000] [--round 1000] [--sb3adam]

``--pairs``: timed (SB3, lockstep) pairs per N, in alternating order (AB, BA, ...).
``--learning-starts`` overrides the preset's 1000 random steps (a long run is updates almost only:
fewer random steps measure that in less time; the ratio counts every step either way).
"""

from __future__ import annotations

import argparse
import statistics
import time

import _util
from bench_gail_lean import learner, report, setup, timed, train

from capctl.agents.gail_lockstep import LockstepGAIL  # noqa: E402
from capctl.agents.lockstep import capture_rng  # noqa: E402

TARGET_N8 = 2.5
TARGET_SB3ADAM_N3 = 1.3


def _timed(obj, name: str, acc: list[float]) -> None:
    """Wrap ``obj.name`` so its wall time adds up in ``acc[0]`` (a measurement of the real call)."""
    fn = getattr(obj, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.perf_counter() - t0

    setattr(obj, name, wrapper)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="4,8")
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--learning-starts", type=int, default=None, help="override the preset's learning_starts")
    ap.add_argument("--round", type=int, default=1000, help="gen_train_timesteps per GAIL round")
    ap.add_argument("--buffer", type=int, default=100_000)
    ap.add_argument("--lean-baseline", action="store_true", help="also time one lean learner per repeat")
    ap.add_argument("--sb3adam", action="store_true", help="lockstep-sb3adam against one lean-sb3adam learner")
    args = ap.parse_args(argv)
    base, gen = ("lean-sb3adam", "lean-sb3adam") if args.sb3adam else ("sb3", "lean")
    base_name = "lean-sb3adam learner" if args.sb3adam else "SB3 learner"
    ns = [int(x) for x in args.n.split(",")]
    print(_util.machine_line())
    spec, algo, cfg, demos, tmp = setup(args.round)
    steps = args.timesteps - args.timesteps % args.round
    shares: list[tuple[float, float, float]] = []  # (relabel, discriminator, total) s per lockstep run

    def single(trainer: str) -> None:
        train(learner(spec, algo, cfg, demos, tmp, seed=0, steps=steps, trainer=trainer, buffer=args.buffer,
                      learning_starts=args.learning_starts), steps)

    def lockstep(n: int) -> None:
        t0 = time.perf_counter()
        gs, rngs = [], []
        relabel, disc = [0.0], [0.0]
        for s in range(n):
            g = learner(spec, algo, cfg, demos, tmp, seed=s, steps=steps, trainer=gen, buffer=args.buffer,
                        learning_starts=args.learning_starts)
            rngs.append(capture_rng())
            _timed(g.gen, "batch_rewards", relabel)
            _timed(g, "train_discriminator", disc)
            gs.append(g)
        LockstepGAIL(gs, [steps] * n, rngs).learn()
        shares.append((relabel[0], disc[0], time.perf_counter() - t0))

    rows = []
    for n in ns:
        times: dict[str, list[tuple[float, float]]] = {"sb3": [], "lockstep": [], "lean": []}
        shares.clear()
        for r in range(args.pairs):
            for which in ("sb3", "lockstep") if r % 2 == 0 else ("lockstep", "sb3"):
                times[which].append(timed((lambda: single(base)) if which == "sb3" else (lambda n=n: lockstep(n))))
            if args.lean_baseline:
                times["lean"].append(timed(lambda: single("lean")))
        pairs = [n * tp[1] / tl[1] for tp, tl in zip(times["sb3"], times["lockstep"])]
        print(f"  N={n}: ratio per AB pair (CPU time) " + ", ".join(f"{x:.2f}" for x in pairs), flush=True)
        rel = statistics.median(s[0] / s[2] for s in shares)
        dis = statistics.median(s[1] / s[2] for s in shares)
        print(f"  N={n}: of the lockstep run's wall time, relabeling the batches {rel:.1%}, the discriminators' "
              f"rounds {dis:.1%} (one per learner)", flush=True)
        target = (TARGET_SB3ADAM_N3 if n == 3 else None) if args.sb3adam else (TARGET_N8 if n == 8 else None)
        report(f"lockstep{'-sb3adam' if args.sb3adam else ''} learners N={n:2d} per run vs {base_name}", times,
               "sb3", "lockstep", steps, n, target)
        if times["lean"]:
            report(f"lockstep learners N={n:2d} per run vs lean learner", times, "lean", "lockstep", steps, n, None)
        med = {k: statistics.median(t[1] for t in v) for k, v in times.items() if v}
        rows.append((n, steps / med["sb3"], n * steps / med["lockstep"]))
    print(f"\n| N | {base_name} steps/s (CPU time) | lockstep steps/s per run (CPU time) | ratio |\n"
          "| ---: | ---: | ---: | ---: |")
    for n, sp, sl in rows:
        print(f"| {n} | {sp:.0f} | {sl:.0f} | {sl / sp:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
