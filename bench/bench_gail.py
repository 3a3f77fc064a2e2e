"""GAIL with SAC as generator against the plain SAC expert, same env, hyperparameters and steps.

* ``sac``: ``SAC.learn(N)`` with the expert's hyperparameters (what ``capctl train expert`` runs);
* ``gail``: N generator steps of ``capctl.agents.imitate.build_gail`` (imitation's GAIL, SAC
  generator with the relabeling replay buffer, ``gen_train_timesteps`` per round, 4
  discriminator updates per round), from smoke rollouts of an untrained expert; its generator on
  SB3's own update (``trainer="sb3"``) like the expert here, so the difference is GAIL's
  (``bench_gail_lean.py`` compares the lean generator with it).

The GAIL overhead (gail time - sac time) is the discriminator's training plus the relabeling of
every sampled SAC batch; it is reported as a fraction of the SAC update time (sac time minus
the env time, measured by stepping the env alone). Target: well under half (<= 0.5).

    python bench/bench_gail.py [--timesteps 4000] [--repeats 1]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import _util  # noqa: F401
import numpy as np  # noqa: E402

from capctl.agents import experts, imitate  # noqa: E402
from capctl.config import load_matrix  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--round", type=int, default=1000, help="gen_train_timesteps per GAIL round")
    args = ap.parse_args(argv)
    print(_util.machine_line())
    m = load_matrix(_util.REPO_ROOT / "experiments.toml")
    spec = m.env_spec("1")
    algo = m.algorithm("sac")
    cfg = m.imitation
    import dataclasses

    cfg = dataclasses.replace(cfg, gen_train_timesteps=args.round)
    tmp = Path(tempfile.mkdtemp(prefix="capctl-bench-gail-"))
    expert = experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=1000)
    trajs, _ = imitate.generate_rollouts(experts.policy_function(expert), spec, seed=0, episodes=4)
    imitate.save_rollouts(trajs, tmp / "demos")
    demos = imitate.load_transitions(tmp / "demos")
    _util.limit_torch_threads()
    import torch

    torch.set_num_threads(1)

    def sac() -> None:
        model = experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=100_000)
        model.learn(args.timesteps)

    def gail() -> None:
        g = imitate.build_gail(algo, "sac", spec, demos, cfg, seed=0, total_timesteps=args.timesteps,
                               log_dir=tmp / "log", buffer_size=100_000, trainer="sb3")
        while g.gen.num_timesteps + g.trainer.gen_train_timesteps <= args.timesteps:
            g.round()

    def env_only() -> None:
        env = experts.make_env(spec)
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(args.timesteps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
            if term or trunc:
                env.reset()

    times = _util.interleaved({"env": env_only, "sac": sac, "gail": gail}, repeats=args.repeats)
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, ts in times.items():
        print(f"  {k:5s} per repeat (s): " + " ".join(f"{t:.2f}" for t in ts))
    rate = {k: args.timesteps / v for k, v in med.items()}
    update = med["sac"] - med["env"]
    overhead = med["gail"] - med["sac"]
    print(f"SAC expert: {rate['sac']:,.0f} steps/s; GAIL-SAC: {rate['gail']:,.0f} steps/s "
          f"(ratio {rate['gail'] / rate['sac']:.3f})")
    frac = overhead / update
    print(f"GAIL overhead (discriminator + relabeling): {overhead:.2f} s = {frac:.3f} x the SAC update time "
          f"({update:.2f} s) (must be <= 0.5): {'PASS' if frac <= 0.5 else 'FAIL'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
