"""``capctl train expert`` against a plain SB3 ``SAC.learn`` on the same env and hyperparameters.

Two jobs, one torch thread each, timed side by side (plain, capctl, plain, capctl, ...):

* ``plain``: ``SAC("MlpPolicy", Monitor(env), **paper hyperparameters).learn(N)``, nothing else;
* ``capctl``: ``capctl.pipeline.train_expert`` of the same config into a temp SQLite database:
  the run row, the learning curve (every episode), heartbeats, a progress callback, checkpoints
  (model + replay buffer, every ``--checkpoint-every`` steps) and the final model artifact.

Target: capctl's bookkeeping costs at most 5 %: capctl steps/s >= 0.95 x plain steps/s.

    python bench/bench_train.py [--timesteps 4000] [--repeats 2] [--checkpoint-every 2000]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile

import _util  # noqa: F401  (thread limits before numpy; repo root on sys.path)

from capctl.agents import experts  # noqa: E402
from capctl.config import load_matrix  # noqa: E402
from capctl.pipeline import train_expert  # noqa: E402
from capctl.store.db import Store  # noqa: E402

TARGET = 0.95


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--checkpoint-every", type=int, default=2000)
    ap.add_argument("--buffer-size", type=int, default=100_000)
    args = ap.parse_args(argv)
    print(_util.machine_line())
    m = load_matrix(_util.REPO_ROOT / "experiments.toml")
    prof = dataclasses.replace(m.profile("quick"), name="bench", checkpoint_every=args.checkpoint_every,
                               buffer_size=args.buffer_size)
    m = dataclasses.replace(m, profiles={**m.profiles, "bench": prof})
    spec = m.env_spec("1", profile="bench")
    algo = m.algorithm("sac")
    tmp = tempfile.mkdtemp(prefix="capctl-bench-")
    store = Store(f"sqlite:///{tmp}/bench.db", results_dir=tmp)

    def plain() -> None:
        model = experts.build_model(algo, experts.make_env(spec), seed=0, buffer_size=args.buffer_size)
        model.learn(args.timesteps)

    def capctl() -> None:
        # the same seed as plain (force: a new run each time), so both do exactly the same training
        train_expert(store, m, exp="1", profile="bench", timesteps=args.timesteps, seed=0, force=True,
                     progress=lambda done, total: None)

    _util.limit_torch_threads()
    import torch

    torch.set_num_threads(1)
    times = _util.abba({"plain": plain, "capctl": capctl}, args.repeats)
    _util.report_pair("capctl train expert", times, args.timesteps, TARGET)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
