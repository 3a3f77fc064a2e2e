"""Env steps/s against raw MuJoCo on the same model.

Three loops, timed interleaved (raw, unwrapped, wrapped, raw, ...) in the same process:

* ``raw``: ``mujoco.mj_step(model, data, nstep=frame_skip)`` on ``capctl.sim.task.load_model(spec)``
  with a fixed ``data.ctrl`` -- the physics of one agent step and nothing else;
* ``env (unwrapped)``: ``CapstoneAttitudeEnv.step(action)`` with a fixed action (the env from
  ``gymnasium.make(...).unwrapped``: perturbations, true state, reward, observation, info);
* ``env (gymnasium.make)``: the same through the wrappers ``gymnasium.make`` adds.

The action is zero torque, so the satellite keeps its initial rate (<= 0.5 deg/s) and no
timed step comes after a termination; the work per step does not depend on the torque's value.
Each env is reset (untimed) before each repeat, and the loop does not reset on truncation.

Target: each env's steps/s >= 0.5 x raw steps/s. Exit code 0 either way (a measurement).

    python bench/bench_env.py [--steps 5000] [--repeats 5] [--experiment 1]
"""

from __future__ import annotations

import argparse
import statistics

import _util  # noqa: F401  (thread limits before numpy; repo root on sys.path)
import gymnasium  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import capctl  # noqa: E402
from capctl.config import make_env_spec  # noqa: E402
from capctl.sim.task import evaluation_initial_states, load_model  # noqa: E402

TARGET = 0.5


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="agent steps per timed repeat (default 5000)")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats; the median counts (default 5)")
    ap.add_argument("--experiment", default="1", help="experiment of experiments.toml (default 1)")
    args = ap.parse_args(argv)
    experiment = int(args.experiment) if args.experiment.isdigit() else args.experiment

    spec = make_env_spec(experiment)
    q0, w0 = (x[0] for x in evaluation_initial_states(spec))
    action = np.zeros(3, dtype=np.float32)
    n = args.steps

    # raw MuJoCo on the same model
    model = load_model(spec)
    data = mujoco.MjData(model)

    def raw_setup() -> None:
        mujoco.mj_resetData(model, data)
        data.qpos[3:7] = q0 / np.linalg.norm(q0)
        data.qvel[3:6] = w0
        data.ctrl[:] = action * spec.max_torque_nm
        mujoco.mj_forward(model, data)

    def raw() -> None:
        step, m, d, k = mujoco.mj_step, model, data, spec.frame_skip
        for _ in range(n):
            step(m, d, nstep=k)

    # the env, bare and through gymnasium.make's wrappers (two separate instances)
    wrapped = gymnasium.make(capctl.ENV_ID, experiment=experiment)
    bare = gymnasium.make(capctl.ENV_ID, experiment=experiment).unwrapped
    wrapper_chain = str(wrapped)

    def env_setup(env) -> None:
        env.reset(seed=0, options={"initial_state": (q0, w0)})

    def env_loop(env):
        def run() -> None:
            step = env.step
            for _ in range(n):
                step(action)
        return run

    _util.limit_torch_threads()
    fns = {"raw": raw, "unwrapped": env_loop(bare), "wrapped": env_loop(wrapped)}
    setups = {"raw": raw_setup, "unwrapped": lambda: env_setup(bare), "wrapped": lambda: env_setup(wrapped)}

    # warm-up (untimed): first-call costs, caches
    warm = max(1, n // 20)
    raw_setup()
    for _ in range(warm):
        mujoco.mj_step(model, data, nstep=spec.frame_skip)
    for env in (bare, wrapped):
        env_setup(env)
        for _ in range(warm):
            env.step(action)

    times = _util.interleaved(fns, repeats=args.repeats, setups=setups)

    print(_util.machine_line())
    print(f"experiment {experiment}, frame_skip {spec.frame_skip}, {n} agent steps x "
          f"{args.repeats} repeats, interleaved; wrappers: {wrapper_chain}")
    rates = {}
    for name, ts in times.items():
        med = statistics.median(ts)
        rates[name] = n / med
        print(f"  {name:9s} per repeat (s): " + " ".join(f"{t:.3f}" for t in ts)
              + f"  median {med:.3f} s = {rates[name]:,.0f} steps/s")
    _util.result_line("env step (unwrapped)", rates["unwrapped"], rates["raw"], TARGET)
    _util.result_line("env step (gymnasium.make)", rates["wrapped"], rates["raw"], TARGET)
    wrapped.close()
    bare.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
