"""The GAIL-SAC learner on LeanSAC's update against today's SB3 learner: training steps/s, one thread.

Both are ``capctl.agents.imitate.build_gail`` learners of experiment 1 (imitation's GAIL, the paper's
SAC preset for the generator, the relabeling replay buffer, 4 discriminator updates per round), from
the same demonstrations (rollouts of an untrained expert: the speed does not depend on their
quality) and the same seed, and play ``--timesteps`` generator steps in rounds of ``--round``; after
the 1000 learning-start steps every step is a gradient update. ``lean``: ``trainer="lean"``
(:class:`LearnerSAC`, the default of ``capctl imitate``); ``sb3``: ``trainer="sb3"``
(:class:`LearnerSB3SAC`, SB3's own ``SAC.train``, what every learner trained with before issue 19).
Timed in ABBA order in the same run. Issue 19's target: >= 1.5 x.

    python bench/bench_gail_lean.py [--timesteps 3000] [--repeats 2] [--round 1000] [--ftz-baseline] [--sb3adam]
    python bench/bench_gail_lean.py --interleave [--timesteps 9000] [--round 1000] [--sb3adam]

``--ftz-baseline`` also times the SB3 learner with denormals flushed to zero for its whole run (the
lean update flushes them, ``capctl.agents.lean_sac.denormals_flushed``): the ratio against it is the
part of the speed-up that is not the flush (reported, no target). ``--sb3adam`` also times
``trainer="lean-sb3adam"`` (the lean update with SB3's per-tensor Adam: SB3's learner bit for bit),
against the SB3 learner (the same target: it is SB3's learner made faster) and against the fused
lean learner (no target: what the fused kernel itself buys). Three or more run in rotated order.

Every repeat is timed twice: wall clock (the house style, ``_util``) and the process's CPU time
(``time.process_time``: with one torch thread, the work the process did, whatever share of the cores
the scheduler gave it). On an idle core the two agree; on a machine whose cores are busy with other
trainings the wall clock measures the scheduler as much as the code, and the CPU-time ratio is the
one to read. Both ratios are printed against the target.

``--interleave``: the learners are built once and trained side by side in the one process, one
GAIL round each in turn (the order rotated every cycle: A B C, B C A, ...), each round's CPU time
added to its learner's. Where the machine's speed drifts over tens of seconds (a shared VM: the
same 3000-step SB3 learner took 12.6-17.7 s in one run with nothing else of ours running), whole
trainings timed one after the other compare different speeds of the machine; rounds of a few
seconds, interleaved, see the same drift. Printed: each learner's steps/s over its rounds after
the first (the 1000 learning-start steps without updates), the ratio of those totals against the
target, and the spread of the per-cycle ratios. (The learners share torch's global generator
in turn, so their draws are not those of a learner trained alone: only their times are read.)
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import _util

from capctl.agents import experts, imitate  # noqa: E402
from capctl.agents.lean_sac import denormals_flushed  # noqa: E402
from capctl.config import load_matrix  # noqa: E402

TARGET = 1.5


def demonstrations(spec, algo, tmp: Path):
    """Rollouts of an untrained expert (4 episodes), in imitation's format, as transitions."""
    expert = experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=1000)
    trajs, _ = imitate.generate_rollouts(experts.policy_function(expert), spec, seed=0, episodes=4)
    imitate.save_rollouts(trajs, tmp / "demos")
    return imitate.load_transitions(tmp / "demos")


def learner(spec, algo, cfg, demos, tmp: Path, *, seed: int, steps: int, trainer: str, buffer: int,
            learning_starts: int | None = None):
    return imitate.build_gail(algo, "sac", spec, demos, cfg, seed=seed, total_timesteps=steps,
                              log_dir=tmp / f"log-{trainer}-{seed}", buffer_size=buffer, trainer=trainer,
                              learning_starts=learning_starts)


def train(g, steps: int) -> None:
    """Rounds while a whole round fits (``capctl.pipeline``'s loop)."""
    while g.gen.num_timesteps + g.trainer.gen_train_timesteps <= steps:
        g.round()


def timed(fn) -> tuple[float, float]:
    """(wall s, CPU s of this process) of one call of ``fn``."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def report(label: str, times: dict[str, list[tuple[float, float]]], base: str, cand: str, steps: int, n: int,
           target: float | None) -> None:
    """Each side's repeats (wall / CPU s) and, for wall clock and CPU time, ``cand``'s steps/s (x ``n`` runs)
    against ``base``'s with the ratio (and PASS / FAIL against ``target``, when there is one)."""
    for name in (base, cand):
        print(f"  {name:8s} per repeat (wall / CPU s): " + " ".join(f"{w:.1f}/{c:.1f}" for w, c in times[name]))
    for k, clock in ((0, "wall clock"), (1, "CPU time")):
        rc = n * steps / statistics.median(t[k] for t in times[cand])
        rb = steps / statistics.median(t[k] for t in times[base])
        if target is None:
            print(f"{label} ({clock}, no target): {rc:,.0f} steps/s vs {rb:,.0f} steps/s, ratio {rc / rb:.3f}",
                  flush=True)
        else:
            _util.result_line(f"{label} ({clock})", rc, rb, target)


def interleaved(gs: dict, steps: int) -> dict[str, list[float]]:
    """CPU s of each GAIL round of each learner, rounds taken in turn (order rotated each cycle)."""
    names = list(gs)
    out: dict[str, list[float]] = {n: [] for n in names}

    def left(n: str) -> bool:
        g = gs[n]
        return g.gen.num_timesteps + g.trainer.gen_train_timesteps <= steps

    k = 0
    while any(left(n) for n in names):
        for n in names[k % len(names):] + names[:k % len(names)]:
            if left(n):
                out[n].append(timed(gs[n].round)[1])
        k += 1
    return out


def report_interleaved(label: str, rounds: dict[str, list[float]], base: str, cand: str, round_steps: int,
                       target: float | None) -> None:
    """``cand``'s steps/s against ``base``'s over the rounds after the first, and the per-cycle ratios."""
    for name in (base, cand):
        print(f"  {name:8s} CPU s per round: " + " ".join(f"{t:.2f}" for t in rounds[name]))
    tb, tc = rounds[base][1:], rounds[cand][1:]
    rb, rc = round_steps * len(tb) / sum(tb), round_steps * len(tc) / sum(tc)
    per = sorted(b / c for b, c in zip(tb, tc, strict=True))
    spread = f"per-cycle ratios median {statistics.median(per):.3f}, {per[0]:.3f}-{per[-1]:.3f} over {len(per)}"
    if target is None:
        print(f"{label} (CPU time, interleaved, no target): {rc:,.0f} steps/s vs {rb:,.0f} steps/s, "
              f"ratio {rc / rb:.3f}; {spread}", flush=True)
    else:
        _util.result_line(f"{label} (CPU time, interleaved)", rc, rb, target)
        print(f"  {spread}", flush=True)


def setup(round_steps: int):
    m = load_matrix(_util.REPO_ROOT / "experiments.toml")
    spec, algo = m.env_spec("1"), m.algorithm("sac")
    cfg = dataclasses.replace(m.imitation, gen_train_timesteps=round_steps)
    tmp = Path(tempfile.mkdtemp(prefix="capctl-bench-gail-"))
    demos = demonstrations(spec, algo, tmp)
    _util.limit_torch_threads()
    return spec, algo, cfg, demos, tmp


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--round", type=int, default=1000, help="gen_train_timesteps per GAIL round")
    ap.add_argument("--buffer", type=int, default=100_000)
    ap.add_argument("--ftz-baseline", action="store_true", help="also time the SB3 learner with denormals flushed")
    ap.add_argument("--sb3adam", action="store_true", help="also time the lean learner with SB3's per-tensor Adam")
    ap.add_argument("--interleave", action="store_true", help="train the learners side by side, a round each in turn")
    args = ap.parse_args(argv)
    if args.interleave and args.ftz_baseline:
        ap.error("--interleave times the learners as they are: leave --ftz-baseline out")
    print(_util.machine_line())
    spec, algo, cfg, demos, tmp = setup(args.round)
    steps = args.timesteps - args.timesteps % args.round  # whole rounds

    if args.interleave:
        trainers = {"sb3": "sb3", "lean": "lean", **({"sb3adam": "lean-sb3adam"} if args.sb3adam else {})}
        gs = {n: learner(spec, algo, cfg, demos, tmp, seed=0, steps=steps, trainer=t, buffer=args.buffer)
              for n, t in trainers.items()}
        rounds = interleaved(gs, steps)
        report_interleaved("GAIL-SAC learner on LeanSAC vs SB3 learner", rounds, "sb3", "lean", args.round, TARGET)
        if args.sb3adam:
            report_interleaved("lean learner with SB3's Adam (lean-sb3adam) vs SB3 learner", rounds, "sb3", "sb3adam",
                               args.round, TARGET)
            report_interleaved("fused lean learner vs lean-sb3adam", rounds, "sb3adam", "lean", args.round, None)
        return 0

    def run(trainer: str) -> None:
        train(learner(spec, algo, cfg, demos, tmp, seed=0, steps=steps, trainer=trainer, buffer=args.buffer), steps)

    def sb3() -> None:
        run("sb3")

    def lean() -> None:
        run("lean")

    def sb3_ftz() -> None:
        with denormals_flushed():
            sb3()

    def sb3adam() -> None:
        run("lean-sb3adam")

    fns = {"sb3": sb3, "lean": lean, **({"sb3_ftz": sb3_ftz} if args.ftz_baseline else {}),
           **({"sb3adam": sb3adam} if args.sb3adam else {})}
    times = (_util.abba if len(fns) == 2 else _util.rotated)(fns, args.repeats, timer=timed)
    report("GAIL-SAC learner on LeanSAC vs SB3 learner", times, "sb3", "lean", steps, 1, TARGET)
    if args.ftz_baseline:
        report("lean learner vs SB3 learner with denormals flushed", times, "sb3_ftz", "lean", steps, 1, None)
    if args.sb3adam:
        report("lean learner with SB3's Adam (lean-sb3adam) vs SB3 learner", times, "sb3", "sb3adam", steps, 1,
               TARGET)
        report("fused lean learner vs lean-sb3adam", times, "sb3adam", "lean", steps, 1, None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
