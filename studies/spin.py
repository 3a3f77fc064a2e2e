"""Where a policy leaves the satellite: pointing error and body rate, split along and across the antenna.

For an expert run (its final model, or ``--checkpoint STEP``) and for the PD baseline, simulates the
six evaluation states over ``--horizon`` seconds and prints, per state, the mean over the last third
of: the true pointing error, the rate about the antenna axis (roll, which does not move the antenna)
and the rate across it (which does). ``docs/learning.md`` reports what these showed.

    python studies/spin.py --run 37 [--checkpoint 150000] [--horizon 300]

Why it is worth looking at: with the antenna on the intermediate axis y, Euler's equation
``J_y w_y' = (J_z - J_x) w_z w_x`` turns every slew about an axis between x and z into roll, and the
paper's reward never asks for the roll to be taken out again.
"""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np

from capctl.agents import experts
from capctl.config import env_spec_from_dict
from capctl.evaluation.runner import make_controller
from capctl.runs import spec_of
from capctl.sim.task import AttitudeTask, evaluation_initial_states, evaluation_seeds, load_model
from capctl.store import repo
from capctl.store.db import Store, default_db_url


def simulate(spec, policy, horizon_s: float) -> dict[str, np.ndarray]:
    """Per-state means over the last third of the horizon (deg, deg/s)."""
    model = load_model(spec)
    q0, w0 = evaluation_initial_states(spec)
    task = AttitudeTask(spec, model, [mujoco.MjData(model) for _ in range(len(q0))])
    rngs = [np.random.default_rng(s) for s in evaluation_seeds(spec)]
    obs = task.reset(q0, w0, rngs)
    steps = int(round(horizon_s / task.dt))
    a = np.asarray(spec.antenna_axis, dtype=float)
    alpha, roll, across = [], [], []
    for _ in range(steps):
        r = task.step(policy(obs), rngs)
        obs = r.obs
        w_roll = r.rate @ a
        alpha.append(np.degrees(r.alpha))
        roll.append(np.degrees(np.abs(w_roll)))
        across.append(np.degrees(np.linalg.norm(r.rate - np.outer(w_roll, a), axis=1)))
    tail = slice(2 * steps // 3, None)
    return {k: np.mean(np.array(v)[tail], axis=0) for k, v in
            (("alpha_deg", alpha), ("roll_rate_deg_s", roll), ("across_rate_deg_s", across))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=int, required=True)
    ap.add_argument("--checkpoint", type=int, default=None, help="a checkpoint's step (default: the final model)")
    ap.add_argument("--horizon", type=float, default=300.0)
    args = ap.parse_args()
    store = Store(default_db_url())
    run = repo.get_run(store, args.run)
    spec = env_spec_from_dict(run.config["env"], None)
    if args.checkpoint is None:
        art = repo.latest_artifact(store, run.id, "model")
    else:
        art = next((c for c in repo.artifacts_of(store, run.id, "checkpoint") if c.step == args.checkpoint), None)
    if art is None:
        raise SystemExit(f"run {args.run} has no such model")
    sac = experts.load_model(spec_of(run.kind, run.config).algo, repo.verified_artifact_path(store, art))
    for label, policy in ((f"run {args.run} @ {art.step}", experts.policy_function(sac)),
                          ("PD", make_controller(spec, "pd").act)):
        res = simulate(spec, policy, args.horizon)
        print(json.dumps({"policy": label, **{k: [round(float(x), 2) for x in v] for k, v in res.items()}}))


if __name__ == "__main__":
    main()
