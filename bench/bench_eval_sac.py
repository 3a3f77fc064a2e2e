"""Evaluating a SAC policy from the six initial states over T, against raw MuJoCo for the same steps.

* ``sac``: ``evaluate_policy`` with ``capctl.agents.experts.policy_function`` (one batched
  forward pass for the six states per agent step), the way ``capctl evaluate --run`` does it;
* ``sac_predict``: the same with SB3's ``model.predict(obs, deterministic=True)`` per step;
* ``raw``: ``mj_step(nstep=10)`` alone on six ``MjData`` for the same number of steps.

Reported: the times and their ratios to raw (no target is set by the issue; it asks for the
figure). The policy is an untrained SAC MlpPolicy (two 256-unit layers): a trained one costs the
same per forward pass.

    python bench/bench_eval_sac.py [--horizon 2500] [--repeats 1]
"""

from __future__ import annotations

import argparse
import statistics

import _util  # noqa: F401
import mujoco  # noqa: E402

from capctl.agents import experts  # noqa: E402
from capctl.config import load_matrix  # noqa: E402
from capctl.evaluation.batch import evaluate_policy  # noqa: E402
from capctl.sim.task import evaluation_initial_states, load_model  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=2500.0)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    print(_util.machine_line())
    m = load_matrix(_util.REPO_ROOT / "experiments.toml")
    spec = m.env_spec("1", eval_horizon_s=args.horizon)
    model = experts.build_model(m.algorithm("sac"), experts.make_env(spec), seed=0, buffer_size=1000)
    _util.limit_torch_threads()
    fast = experts.policy_function(model)
    steps = int(round(args.horizon / 0.1))
    mj = load_model(spec)
    q0, w0 = evaluation_initial_states(spec)

    def raw() -> None:
        datas = [mujoco.MjData(mj) for _ in range(len(q0))]
        for d, q, w in zip(datas, q0, w0, strict=True):
            d.qpos[3:7], d.qvel[3:6] = q, w
        for _ in range(steps):
            for d in datas:
                mujoco.mj_step(mj, d, nstep=10)

    times = _util.interleaved({
        "raw": raw,
        "sac": lambda: evaluate_policy(spec, fast),
        "sac_predict": lambda: evaluate_policy(spec, lambda o: model.predict(o, deterministic=True)[0]),
    }, repeats=args.repeats)
    med = {k: statistics.median(v) for k, v in times.items()}
    n = steps * len(q0)
    for k, t in med.items():
        print(f"  {k:12s} {t:7.2f} s  ({n / t:,.0f} agent steps/s)  ratio to raw {t / med['raw']:.2f}")
    print(f"SAC evaluation over T = {args.horizon:g} s from {len(q0)} states ({n:,} agent steps): "
          f"{med['sac']:.1f} s, {med['sac'] / med['raw']:.2f} x raw physics; "
          f"with per-step model.predict: {med['sac_predict']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
