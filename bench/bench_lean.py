"""LeanSAC against plain SB3 SAC: training steps/s on the same env and hyperparameters, one thread.

Both learn ``--timesteps`` steps of experiment 1 with the paper's SAC preset (after 1000 learning
starts every step is a gradient update), timed in ABBA order in the same run. Issue 7's target for
the lean single-run trainer: >= 1.5 x.

    python bench/bench_lean.py [--timesteps 3000] [--repeats 4] [--ftz-baseline]

``--from-checkpoint results/runs/<run>/checkpoint_<step>.zip`` starts both trainers from that state
of a capctl expert run (its weights, Adam moments and entropy coefficient, and the replay buffer
``replay_<step>.pkl`` beside it) instead of from scratch: a long run's speed, where SB3's Adam
moments have decayed into denormal floats (``docs/benchmarks.md``). Every step is then an update.

``--ftz-baseline`` also times plain SB3 with denormals flushed to zero for its whole run (LeanSAC
flushes them during its update, ``capctl.agents.lean_sac.denormals_flushed``): the ratio against
it is the part of the speed-up that is not the flush (reported, no target). The three then run in
rotated order.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import _util

from capctl.agents import experts  # noqa: E402
from capctl.agents.lean_sac import denormals_flushed  # noqa: E402

TARGET = 1.5


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--ftz-baseline", action="store_true", help="also time plain SB3 with denormals flushed")
    ap.add_argument("--from-checkpoint", type=Path, help="a capctl checkpoint zip to start both trainers from")
    args = ap.parse_args(argv)
    print(_util.machine_line())
    spec, algo = _util.exp1_sac()

    ck = args.from_checkpoint
    if ck is not None and not ck.is_file():
        ap.error(f"no checkpoint at {ck}")
    replay = ck.with_name(ck.name.replace("checkpoint_", "replay_").replace(".zip", ".pkl")) if ck else None
    if replay is not None and not replay.is_file():
        ap.error(f"no replay buffer beside the checkpoint ({replay})")

    def run(trainer: str) -> None:
        if ck is None:
            experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000,
                                trainer=trainer).learn(args.timesteps)
            return
        m = experts.load_model(algo, ck, env=experts.make_env(spec), trainer=trainer)
        m.load_replay_buffer(replay)
        m.learn(args.timesteps, reset_num_timesteps=False)

    def plain() -> None:
        run("sb3")

    def lean() -> None:
        run("lean")

    def plain_ftz() -> None:
        with denormals_flushed():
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
