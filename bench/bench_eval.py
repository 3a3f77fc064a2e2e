"""Batched evaluation of the PD baseline against raw MuJoCo for the same number of steps.

Two jobs, timed side by side (raw, eval, raw, eval, ...) in the same process:

* ``eval``: ``capctl.evaluation.batch.evaluate_policy`` of the PD controller
  (``capctl.control.pd.RateCommandController``, inertia ``model.body_inertia[1]``) from the six
  evaluation initial states over the horizon T (default 2500 s = 25,000 agent steps per state,
  150,000 in all) -- the whole call: model load, perturbations, reward, observation, policy,
  traces and metrics;
* ``raw``: ``mujoco.mj_step(model, data, nstep=frame_skip)`` alone on six ``MjData`` (same
  model, same initial states, zero ctrl), stepped in lockstep for the same number of agent steps.

Target: eval time <= 2 x raw time (eval steps/s >= 0.5 x raw steps/s). Exit code 0 either way.

    python bench/bench_eval.py [--horizon 2500] [--repeats 2] [--experiment 1]
"""

from __future__ import annotations

import argparse
import statistics

import _util  # noqa: F401  (thread limits before numpy; repo root on sys.path)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from capctl.config import make_env_spec  # noqa: E402
from capctl.control.pd import RateCommandController  # noqa: E402
from capctl.evaluation.batch import evaluate_policy  # noqa: E402
from capctl.sim.task import evaluation_initial_states, load_model  # noqa: E402

TARGET = 0.5  # throughput ratio; the same as eval time <= 2 x raw time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=2500.0, help="evaluation horizon T in s (default 2500)")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved repeats; the median counts (default 2)")
    ap.add_argument("--experiment", default="1", help="experiment of experiments.toml (default 1)")
    args = ap.parse_args(argv)
    experiment = int(args.experiment) if args.experiment.isdigit() else args.experiment

    spec = make_env_spec(experiment)
    model = load_model(spec)
    dt = model.opt.timestep * spec.frame_skip
    steps = int(round(args.horizon / dt))  # per state, as evaluate_policy counts them
    q0, w0 = evaluation_initial_states(spec)
    n_states = len(q0)
    total = n_states * steps

    controller = RateCommandController(
        inertia=tuple(float(x) for x in model.body_inertia[1]),
        antenna_axis=spec.antenna_axis,
        max_torque_nm=spec.max_torque_nm,
        obs_rate_scale_deg_s=spec.rate_obs_scale_deg_s,
        observation=spec.observation,
    )

    datas = [mujoco.MjData(model) for _ in range(n_states)]

    def raw_setup() -> None:
        for d, q, w in zip(datas, q0, w0, strict=True):
            mujoco.mj_resetData(model, d)
            d.qpos[3:7] = q / np.linalg.norm(q)
            d.qvel[3:6] = w
            mujoco.mj_forward(model, d)

    def raw() -> None:
        step, m, k = mujoco.mj_step, model, spec.frame_skip
        for _ in range(steps):
            for d in datas:
                step(m, d, nstep=k)

    results = []

    def run_eval() -> None:
        results.append(evaluate_policy(spec, controller, horizon_s=args.horizon))

    _util.limit_torch_threads()
    # warm-up (untimed): a few seconds of simulated time through both paths
    raw_setup()
    for _ in range(50):
        for d in datas:
            mujoco.mj_step(model, d, nstep=spec.frame_skip)
    evaluate_policy(spec, controller, horizon_s=5.0)

    times = _util.interleaved({"raw": raw, "eval": run_eval}, repeats=args.repeats,
                              setups={"raw": raw_setup})
    res = results[-1]
    assert res.n_steps == total, (res.n_steps, total)

    print(_util.machine_line())
    print(f"experiment {experiment}, horizon {args.horizon:g} s: {n_states} states x {steps:,} agent steps "
          f"= {total:,} agent steps (nstep={spec.frame_skip}), {args.repeats} repeats, interleaved")
    med = {name: statistics.median(ts) for name, ts in times.items()}
    for name, ts in times.items():
        print(f"  {name:4s} per repeat (s): " + " ".join(f"{t:.2f}" for t in ts)
              + f"  median {med[name]:.2f} s = {total / med[name]:,.0f} steps/s")
    print(f"  eval wall_s reported by evaluate_policy (last repeat): {res.wall_s:.2f} s")
    m = res.mean
    print(f"  PD result (sanity): mean rms {m['rms_deg']:.3f} deg, duty {m['duty_cycle']:.4f}, "
          f"rate limit exceeded: {sum(x is not None for x in res.rate_limit_exceeded_s)} of {n_states}")
    print(f"eval time {med['eval']:.2f} s vs raw time {med['raw']:.2f} s: {med['eval'] / med['raw']:.3f} x raw "
          f"(must be <= {1 / TARGET:g})")
    _util.result_line("PD evaluation (evaluate_policy)", total / med["eval"], total / med["raw"], TARGET)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
