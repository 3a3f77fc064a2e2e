"""Every experiment of the matrix is observable in principle.

What the true pointing error depends on must be recoverable from what the agent sees: two true
states that produce the same observation must have the same true error. The test does not
assume how an observation is built. For a random true attitude it searches the attitudes that
give the same observation (least squares over a rotation, from many random starts, through the
real :class:`~capctl.sim.task.AttitudeTask`), and compares their true errors. The perturbation
RNGs are seeded alike for both states, so noise, bias and drift draw the same numbers: what is
compared is the deterministic map from the true state to the observation.

A future perturbation or observation that hides the target from the agent fails here. The old
misalignment (``q' = dq (x) q`` in Hamilton form, issue 17) is the negative control: the same
search finds attitudes it cannot tell apart whose true errors differ by tens of degrees.
"""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from capctl.config import Matrix
from capctl.sim.perturbations import Misalignment, PerturbationStack
from capctl.sim.task import AttitudeTask, load_model

pytestmark = pytest.mark.usefixtures("repo_cwd")

LEGACY_OBS = ("q_perceived", "rate_measured", "target_body")


def _task(spec) -> AttitudeTask:
    model = load_model(spec)
    return AttitudeTask(spec, model, [mujoco.MjData(model)])


def _observe(task: AttitudeTask, q: np.ndarray, w: np.ndarray, seed: int) -> np.ndarray:
    """The observation of true state (q, w) with the perturbations' RNG seeded ``seed``."""
    rngs = [np.random.default_rng(seed)]
    task.perturbations.reset(rngs)
    return task.observe(q[None].copy(), w[None].copy(), rngs)[0].astype(float)


def _alpha(task: AttitudeTask, q: np.ndarray) -> float:
    return float(task.pointing_error(q[None].copy())[0])


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat(scalar_first=True)


def indistinguishable_error_gap(task: AttitudeTask, n_states: int = 6, n_starts: int = 8, seed: int = 0
                                ) -> tuple[float, int]:
    """(largest |true error difference| in rad between attitudes with the same observation, pairs found)."""
    rng = np.random.default_rng(seed)
    worst, found = 0.0, 0
    for k in range(n_states):
        q1 = _wxyz(Rotation.random(random_state=rng))
        w = rng.uniform(-0.01, 0.01, size=3)
        target = _observe(task, q1, w, seed=1000 + k)
        a1 = _alpha(task, q1)
        for _ in range(n_starts):
            start = Rotation.random(random_state=rng)

            def residual(r, start=start, w=w, k=k, target=target):
                q = _wxyz(Rotation.from_rotvec(r) * start)
                return _observe(task, q, w, seed=1000 + k) - target

            sol = least_squares(residual, np.zeros(3), xtol=1e-12, ftol=1e-12, gtol=1e-12, diff_step=1e-4)
            if np.max(np.abs(sol.fun)) > 1e-5:  # a local minimum off the fiber: not the same observation
                continue
            q2 = _wxyz(Rotation.from_rotvec(sol.x) * start)
            found += 1
            worst = max(worst, abs(_alpha(task, q2) - a1))
    return worst, found


@pytest.mark.parametrize("observation", ["matrix", "legacy"])
def test_every_experiment_is_observable(matrix: Matrix, observation: str):
    """Same observation, same true error, for every experiment and variant of experiments.toml."""
    gaps = {}
    for e in matrix.experiments:
        spec = matrix.env_spec(e.key)
        if observation == "legacy":
            spec = spec.with_overrides(observation=LEGACY_OBS)
        gap, found = indistinguishable_error_gap(_task(spec))
        assert found >= 12, f"experiment {e.key}: the search found only {found} attitudes with the same observation"
        gaps[e.key] = math.degrees(gap)
    bad = {k: round(v, 3) for k, v in gaps.items() if v > 0.05}
    assert not bad, f"experiments whose true error the agent cannot observe (deg): {bad}"


def test_the_inertial_frame_misalignment_is_caught(matrix: Matrix):
    """The negative control: the pre-fix product (q' = dq (x) q, Hamilton) on experiment 5."""
    spec = matrix.env_spec(5)
    task = _task(spec)
    gap_body, _ = indistinguishable_error_gap(task)
    mis = next(p for p in spec.perturbations if p.kind == "misalignment")
    old = Misalignment(euler_321_deg=tuple(dict(mis.params)["euler_321_deg"]), frame="inertial")
    others = [p for p in task.perturbations if not isinstance(p, Misalignment)]
    task.perturbations = PerturbationStack([*others, old])
    gap_old, found = indistinguishable_error_gap(task)
    assert found >= 12
    assert math.degrees(gap_body) < 0.05
    assert math.degrees(gap_old) > 10.0, f"the old product went unnoticed (gap {math.degrees(gap_old):.2f} deg)"


def test_runs_recorded_with_the_old_misalignment_never_mix_in(tmp_path, matrix):
    """A run whose recorded env names the misalignment without its frame (every run of experiments
    5-8 before the fix) is refused when rebuilt and left out of every report row, with a note."""
    from capctl import pipeline
    from capctl.config import ConfigError, env_spec_from_dict
    from capctl.report import tables
    from capctl.store import repo
    from capctl.store.db import Store

    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", tmp_path)
    e = matrix.experiment(8)
    exp_id = repo.ensure_experiment(st, e.key, e.id, e.variant, e.description, e.perturbations)
    new = pipeline.expert_config(matrix, "8", "sac", None, 0, "quick", None)
    old = json.loads(json.dumps(new))
    for p in old["env"]["perturbations"]:
        if p["kind"] == "misalignment":
            del p["params"]["frame"]
    assert repo.config_hash(old) != repo.config_hash(new)
    with pytest.raises(ConfigError, match="without its frame"):
        env_spec_from_dict(old["env"], matrix.env.model_path.parent)
    env_spec_from_dict(new["env"], matrix.env.model_path.parent)  # the new record rebuilds

    ids = {}
    for name, cfg in (("new", new), ("old", old)):  # the old run is the newer: per seed the newest would win
        rid = repo.create_run(st, name=name, kind="expert", experiment_id=exp_id, config=cfg, versions={},
                              git_commit=None, seed=0, algo="sac", reward="refined", profile="quick")
        repo.finish_run(st, rid)
        ev_cfg = {**pipeline.evaluation_config("8", matrix.env_spec(8), run_id=rid), "env": cfg["env"]}
        eid = repo.create_run(st, name=f"{name}-eval", kind="evaluation", experiment_id=exp_id, config=ev_cfg,
                              versions={}, git_commit=None, parent_run_id=rid, profile="quick")
        repo.add_eval_results(st, eid, [{"state_index": i, "initial_error_deg": 90.0, "rms_deg": 5.0,
                                         "duty_cycle": 0.9 if name == "new" else 0.1, "max_deg": 90.0,
                                         "min_deg": 1.0, "episode_return": 0.0, "rate_limit_exceeded_s": None}
                                        for i in range(6)])
        repo.finish_run(st, eid)
        ids[name] = rid
    df = tables.paper_table(st, matrix, 3, profile="quick")
    expert = df[df["row"] == "expert"]
    assert list(expert["runs"]) == [str(ids["new"])]  # the old run is never taken
    assert expert["duty cycle"].iloc[0] == pytest.approx(0.9)
    assert any("pre-fix misalignment" in n and str(ids["old"]) in n for n in df.attrs["notes"])
    st.dispose()
