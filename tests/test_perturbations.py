"""The perturbations of the paper's "Perturbations Parameters": statistics and exact behaviour.

Statistical checks use fixed seeds (so they are deterministic) and bounds of about five
standard errors (so a correct implementation passes with any seed, and a wrong scale, a
missing sqrt(dt), a frozen draw or a shared draw across axes fails by far).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import DEG, rot
from scipy import stats
from scipy.spatial.transform import Rotation

from capctl.sim.perturbations import Misalignment, TorqueFailure
from capctl.sim.quaternion import quat_from_euler321
from capctl.sim.registry import PerturbationSpec

EXPERIMENTS_TEXT = (Path(__file__).resolve().parents[1] / "experiments.toml").read_text(encoding="utf-8")

pytestmark = pytest.mark.usefixtures("repo_cwd")

AGENT_DT = 0.1


#: the 10-float observation whose slices these tests read (perceived q, rate / 10 deg/s, target)
FULL = ("q_perceived", "rate_measured", "target_body")


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


# --------------------------------------------------------------------------- gyro noise
def test_gyro_noise_statistics(matrix):
    p = matrix.perturbations["gyro_noise"].build(agent_dt=AGENT_DT)
    rng = np.random.default_rng(101)
    p.reset([rng])
    rate = np.array([[0.01, -0.02, 0.03]])
    n = 20000
    eps = np.concatenate([p.measure_rate(rate, [rng]) - rate for _ in range(n)]) / DEG  # deg/s, (n, 3)
    se = 1.0 / math.sqrt(n)
    np.testing.assert_allclose(eps.std(axis=0), 0.1, rtol=5 * se / math.sqrt(2))  # std of a std ~ 1/sqrt(2n)
    assert np.all(np.abs(eps.mean(axis=0)) < 5 * 0.1 * se)  # zero mean
    for i in range(3):
        assert abs(_corr(eps[1:, i], eps[:-1, i])) < 5 * se  # fresh every step (no memory)
        for j in range(i + 1, 3):
            assert abs(_corr(eps[:, i], eps[:, j])) < 5 * se  # independent per axis
    # Gaussian
    assert stats.kstest(eps.ravel() / 0.1, "norm").pvalue > 1e-3


def test_gyro_noise_in_env_is_fresh_and_observed(make_env, rollout):
    env = make_env(10, observation=FULL, rate_obs_scale_deg_s=10.0)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(1500, 3))
    obs, _, _, _, infos = rollout(env, actions, seed=5)
    eps = np.array([i["rate_measured"] - i["rate_true"] for i in infos]) / DEG
    assert np.abs(eps.std(axis=0) - 0.1).max() < 0.1 * 5 / math.sqrt(2 * len(eps))
    assert np.all(np.abs(eps.mean(axis=0)) < 5 * 0.1 / math.sqrt(len(eps)))
    assert np.all(eps[1:] != eps[:-1])  # a new draw every agent step, on every axis
    assert abs(_corr(eps[1:, 0], eps[:-1, 0])) < 0.15
    # the observation carries the measured rate, not the true one
    for o, i in zip(obs, infos):
        np.testing.assert_array_equal(o[4:7], (i["rate_measured"] / math.radians(10.0)).astype(np.float32))
    assert all(np.abs(o[4:7] - i["rate_true"] / math.radians(10.0)).max() > 1e-5 for o, i in zip(obs, infos))
    # the attitude is not perturbed in experiment 10
    for i in infos:
        np.testing.assert_array_equal(i["attitude_perceived"], np.where(i["attitude_true"][0] < 0, -1, 1)
                                      * i["attitude_true"])


# --------------------------------------------------------------------------- gyro bias
def test_gyro_bias_distribution_across_episodes(matrix):
    p = matrix.perturbations["gyro_constant"].build(agent_dt=AGENT_DT)
    n = 4000
    drawn = p.reset([np.random.default_rng(10_000 + s) for s in range(n)])
    b = drawn["gyro_bias_rad_s"] / DEG  # (n, 3) deg/s
    assert b.shape == (n, 3)
    se = 1.0 / math.sqrt(n)
    np.testing.assert_allclose(b.std(axis=0), 0.1, rtol=5 * se / math.sqrt(2))
    assert np.all(np.abs(b.mean(axis=0)) < 5 * 0.1 * se)
    assert abs(_corr(b[:, 0], b[:, 1])) < 5 * se
    assert stats.kstest(b.ravel() / 0.1, "norm").pvalue > 1e-3


def test_gyro_bias_constant_within_episode(make_env, rollout):
    env = make_env(9)
    actions = np.random.default_rng(1).uniform(-1, 1, size=(300, 3))
    biases = []
    for seed in (1, 2, 3):
        _, _, _, _, infos = rollout(env, actions, seed=seed)
        bias = infos[0]["perturbation"]["gyro_constant/gyro_bias_rad_s"]
        assert bias.shape == (3,)
        for i in infos:  # the reset observation included
            np.testing.assert_allclose(i["rate_measured"] - i["rate_true"], bias, rtol=0, atol=1e-15)
            np.testing.assert_array_equal(i["perturbation"]["gyro_constant/gyro_bias_rad_s"], bias)
        biases.append(bias)
    assert not np.allclose(biases[0], biases[1]) and not np.allclose(biases[1], biases[2])
    assert np.all(np.abs(np.array(biases)) < 0.6 * DEG)  # 6 sigma


# --------------------------------------------------------------------------- gyro drift
def test_gyro_drift_is_a_random_walk_with_linear_variance(matrix):
    spec = matrix.perturbations["gyro_drift_1e-2"]
    p = spec.build(agent_dt=AGENT_DT)
    sigma = dict(spec.params)["sigma_deg_s_sqrt_s"] * DEG  # rad/s per sqrt(s)
    assert sigma == pytest.approx(0.01 * DEG)
    n_walks, n_steps = 2000, 200
    rngs = [np.random.default_rng(50_000 + i) for i in range(n_walks)]
    p.reset(rngs)
    zero = np.zeros((n_walks, 3))
    b0 = p.measure_rate(zero, rngs)  # the reset measurement
    np.testing.assert_array_equal(b0, 0.0)  # b(0) = 0
    b = np.stack([p.measure_rate(zero, rngs) for _ in range(n_steps)])  # (steps, walks, 3)
    t = AGENT_DT * np.arange(1, n_steps + 1)
    var = (b**2).mean(axis=(1, 2))  # E b = 0 is known
    ratio = var / (sigma**2 * t)
    n_samples = 3 * n_walks
    assert np.all(np.abs(ratio - 1.0) < 5 * math.sqrt(2.0 / n_samples)), ratio.round(3)
    slope = float(t @ var / (t @ t))  # least squares through the origin
    assert slope / sigma**2 == pytest.approx(1.0, abs=0.05)
    assert np.abs(b.mean(axis=(1, 2))).max() < 5 * sigma * math.sqrt(t[-1] / n_samples)
    # independent increments of variance sigma^2 dt
    inc = np.diff(b, axis=0)
    np.testing.assert_allclose(inc.var(), sigma**2 * AGENT_DT, rtol=0.02)
    assert abs(_corr(inc[1:].ravel(), inc[:-1].ravel())) < 0.01
    # a reset starts a fresh walk at zero
    p.reset(rngs)
    np.testing.assert_array_equal(p.measure_rate(zero, rngs), 0.0)
    assert np.abs(p.measure_rate(zero, rngs)).max() > 0.0


def test_gyro_drift_in_env(make_env, rollout):
    env = make_env("11:1e-2")
    drift = env.task.perturbations.items[0]
    assert drift.dt == pytest.approx(env.task.dt) and env.task.dt == pytest.approx(AGENT_DT)
    _, _, _, _, infos = rollout(env, np.zeros((50, 3)), seed=3)
    np.testing.assert_array_equal(infos[0]["rate_measured"], infos[0]["rate_true"])  # b(0) = 0
    b = np.array([i["rate_measured"] - i["rate_true"] for i in infos])
    assert np.all(b[1:] != b[:-1])
    np.testing.assert_allclose(b[-1], drift.bias[0], rtol=0, atol=1e-15)
    # the default variant of experiment 11 is the 1e-4 level
    env4 = make_env(11)
    assert dict(env4.sim_spec.perturbations[0].params)["sigma_deg_s_sqrt_s"] == 1e-4


# --------------------------------------------------------------------------- torque failure
@pytest.mark.parametrize(("preset", "axes", "gamma"), [("x_fail", [0], 0.1), ("yz_fail", [1, 2], 0.1),
                                                        ("xyz_noise", [0, 1, 2], 0.5)])
def test_torque_failure_factor_is_uniform(matrix, preset, axes, gamma):
    p = matrix.perturbations[preset].build(agent_dt=AGENT_DT)
    rng = np.random.default_rng(7)
    cmd = np.array([[0.1, -0.05, 0.07]])
    n = 10000
    out = np.concatenate([p.actuate(cmd, [rng]) for _ in range(n)])
    xi = out / cmd
    healthy = [i for i in range(3) if i not in axes]
    np.testing.assert_array_equal(out[:, healthy], np.broadcast_to(cmd[:, healthy], (n, len(healthy))))
    for i in axes:
        assert xi[:, i].min() >= gamma and xi[:, i].max() <= 1.0
        assert xi[:, i].mean() == pytest.approx((1 + gamma) / 2, abs=5 * (1 - gamma) / math.sqrt(12 * n))
        assert stats.kstest(xi[:, i], "uniform", args=(gamma, 1 - gamma)).pvalue > 1e-3
        assert abs(_corr(xi[1:, i], xi[:-1, i])) < 5 / math.sqrt(n)  # fresh every control step
    if len(axes) > 1:
        assert abs(_corr(xi[:, axes[0]], xi[:, axes[1]])) < 5 / math.sqrt(n)


def test_torque_failure_in_env_applies_the_failed_torque(make_env, rollout):
    env = make_env(2)  # x_fail, gamma = 0.1
    actions = np.random.default_rng(4).uniform(-1, 1, size=(500, 3))
    _, _, _, _, infos = rollout(env, actions, seed=9)
    pert = infos[0]["perturbation"]
    np.testing.assert_array_equal(pert["x_fail/torque_failure_axes"], [True, False, False])
    assert pert["x_fail/torque_failure_gamma"] == pytest.approx(0.1)
    xi = []
    for a, i in zip(actions, infos[1:]):
        np.testing.assert_array_equal(i["torque_commanded"], a * 0.1)
        np.testing.assert_array_equal(i["torque_applied"][1:], i["torque_commanded"][1:])
        xi.append(i["torque_applied"][0] / i["torque_commanded"][0])
    xi = np.array(xi)
    assert xi.min() >= 0.1 and xi.max() <= 1.0
    assert xi.mean() == pytest.approx(0.55, abs=0.06)
    assert len(np.unique(xi)) == len(xi)


def test_torque_failure_drives_the_physics(make_env, inertia):
    """From rest, one agent step of x torque turns the body at (applied torque) / J_x * dt."""
    env = make_env(2)
    env.reset(seed=2, options={"initial_state": ([1.0, 0, 0, 0], [0.0, 0, 0])})
    *_, info = env.step(np.array([1.0, 0.0, 0.0]))
    m_app = info["torque_applied"][0]
    assert 0.01 <= m_app < 0.1
    np.testing.assert_allclose(info["rate_true"], [m_app / inertia[0] * AGENT_DT, 0, 0], rtol=1e-12, atol=1e-18)


def test_dead_axis_gives_exactly_zero_torque(make_env, spec1, rollout):
    dead = PerturbationSpec(name="y_dead", kind="torque_failure", params=(("axes", "y"), ("mode", "dead")))
    env = make_env(spec=spec1.with_overrides(perturbations=(dead,)))
    actions = np.random.default_rng(6).uniform(-1, 1, size=(50, 3))
    _, _, _, _, infos = rollout(env, actions, seed=0)
    np.testing.assert_array_equal(infos[0]["perturbation"]["y_dead/torque_failure_axes"], [False, True, False])
    for a, i in zip(actions, infos[1:]):
        assert i["torque_applied"][1] == 0.0
        np.testing.assert_array_equal(i["torque_applied"][[0, 2]], a[[0, 2]] * 0.1)
        np.testing.assert_array_equal(i["torque_commanded"], a * 0.1)
    # a y-only command from rest does nothing at all
    env.reset(seed=0, options={"initial_state": ([1.0, 0, 0, 0], [0.0, 0, 0])})
    for _ in range(20):
        *_, info = env.step(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_array_equal(info["rate_true"], 0.0)
    np.testing.assert_array_equal(info["attitude_true"], [1.0, 0, 0, 0])
    # the object itself, on a batch
    p = TorqueFailure(axes=(0, 2), mode="dead")
    out = p.actuate(np.full((4, 3), 0.05), [np.random.default_rng(i) for i in range(4)])
    np.testing.assert_array_equal(out, [[0.0, 0.05, 0.0]] * 4)


def test_dead_preset_from_toml(toml_copy):
    from capctl.config import load_matrix

    path = toml_copy(append='\n[perturbations.z_dead]\nkind = "torque_failure"\naxes = "z"\nmode = "dead"\n'
                            '\n[[experiment]]\nid = 42\ndescription = "z dead"\nperturbations = ["z_dead"]\n'
                            'timesteps = 10\neval_horizon_s = 10.0\n')
    spec = load_matrix(path).env_spec(42)
    p = spec.perturbations[0].build(agent_dt=AGENT_DT)
    out = p.actuate(np.array([[0.1, 0.1, 0.1]]), [np.random.default_rng(0)])
    np.testing.assert_array_equal(out, [[0.1, 0.1, 0.0]])


def test_xi_drawn_once_per_episode_is_a_constant_gain_redrawn_at_reset(toml_copy, rollout):
    """``redraw = "episode"``: xi ~ U[gamma, 1] drawn at reset, held for the whole episode, reported
    in ``info``, and drawn afresh (independently per axis) at the next reset."""
    from capctl.config import load_matrix
    from capctl.sim.env import CapstoneAttitudeEnv

    path = toml_copy([('axes = "xz"\nmode = "scaled"\ngamma = 0.1\nredraw = "step"',
                       'axes = "xz"\nmode = "scaled"\ngamma = 0.1\nredraw = "episode"')],
                     append='\n[[experiment]]\nid = 42\ndescription = "xz, xi per episode"\n'
                            'perturbations = ["xz_fail"]\ntimesteps = 10\neval_horizon_s = 10.0\n')
    spec = load_matrix(path).env_spec(42)
    assert dict(spec.perturbations[0].params)["redraw"] == "episode"
    env = CapstoneAttitudeEnv(spec)
    actions = np.random.default_rng(3).uniform(-1, 1, size=(60, 3))
    firsts = []
    for seed in range(40):
        _, _, _, _, infos = rollout(env, actions, seed=seed)
        xi0 = infos[0]["perturbation"]["xz_fail/torque_failure_xi"]
        assert xi0.shape == (2,) and np.all((xi0 >= 0.1) & (xi0 <= 1.0))
        for i in infos[1:]:
            m = i["torque_applied"] / i["torque_commanded"]
            np.testing.assert_allclose(m[[0, 2]], xi0, rtol=1e-12)  # the same factor at every step
            assert m[1] == 1.0
        firsts.append(xi0)
    env.close()
    firsts = np.array(firsts)
    assert len(np.unique(firsts[:, 0])) == 40  # a new draw per episode
    assert stats.kstest(firsts.ravel(), "uniform", args=(0.1, 0.9)).pvalue > 1e-3
    # the step mode's factor changes every step (the default preset, as every stored run trained)
    step = TorqueFailure(axes=(0,), gamma=0.1)
    rng = np.random.default_rng(0)
    step.reset([rng])
    out = np.concatenate([step.actuate(np.array([[0.1, 0.0, 0.0]]), [rng]) for _ in range(5)])
    assert len(np.unique(out[:, 0])) == 5


def test_redraw_written_at_its_default_is_the_preset_left_without_it(matrix, toml_copy):
    """``redraw = "step"`` in experiments.toml is recorded as nothing, so every stored run of a
    torque-failure experiment keeps its identity; a dead axis with ``redraw = "episode"`` is refused
    at load with the preset's name."""
    from capctl.config import load_matrix
    from capctl.errors import ConfigError

    assert "redraw" not in dict(matrix.perturbations["x_fail"].params)
    assert 'redraw = "step"' in EXPERIMENTS_TEXT
    bare = load_matrix(toml_copy([('gamma = 0.1                          # failure factor (choice)\nredraw = "step"',
                                   'gamma = 0.1')]))
    assert bare.perturbations["x_fail"] == matrix.perturbations["x_fail"]
    path = toml_copy(append='\n[perturbations.z_dead]\nkind = "torque_failure"\naxes = "z"\nmode = "dead"\n'
                            'redraw = "episode"\n')
    with pytest.raises(ConfigError, match=r"perturbations\.z_dead: .*redraw = 'episode' applies to mode"):
        load_matrix(path)
    with pytest.raises(ValueError, match="redraw"):
        TorqueFailure(axes=(2,), mode="dead", redraw="episode")


# --------------------------------------------------------------------------- misalignment
def _scipy_dq(phi, theta, psi) -> np.ndarray:
    return Rotation.from_euler("ZYX", [psi, theta, phi], degrees=True).as_quat(scalar_first=True)


def _rotation_distance(q1, q2) -> float:
    q1 = np.asarray(q1, float) / np.linalg.norm(q1)
    return float((rot(q1).inv() * rot(q2)).magnitude())


def _same_rotation(q1, q2, atol=1e-12) -> bool:
    q1, q2 = np.asarray(q1, float), np.asarray(q2, float)
    return bool(np.allclose(q1, q2, rtol=0, atol=atol) or np.allclose(q1, -q2, rtol=0, atol=atol))


def test_misalignment_quaternion_is_the_321_euler_rotation(matrix):
    p = matrix.perturbations["misalignment"].build(agent_dt=AGENT_DT)
    assert isinstance(p, Misalignment) and p.euler_321_deg == (15.0, 18.0, 21.0)
    assert _same_rotation(p.dq, _scipy_dq(15.0, 18.0, 21.0))
    # R = Rz(psi) Ry(theta) Rx(phi), written out
    c, s = np.cos, np.sin
    ph, th, ps = np.radians([15.0, 18.0, 21.0])
    rz = np.array([[c(ps), -s(ps), 0], [s(ps), c(ps), 0], [0, 0, 1]])
    ry = np.array([[c(th), 0, s(th)], [0, 1, 0], [-s(th), 0, c(th)]])
    rx = np.array([[1, 0, 0], [0, c(ph), -s(ph)], [0, s(ph), c(ph)]])
    np.testing.assert_allclose(rot(p.dq).as_matrix(), rz @ ry @ rx, atol=1e-14)
    for angles in np.random.default_rng(0).uniform(-170, 170, size=(20, 3)):
        assert _same_rotation(quat_from_euler321(*np.radians(angles)), _scipy_dq(*angles))


def test_misalignment_in_env_observes_q_times_dq_a_body_frame_error(make_env, rollout):
    """The paper's q' = dq (x) q (scalar-last product) is q' = q (x) dq in Hamilton form: the
    sensor rotated in the body. Its consequence: the true target in body coordinates is R(dq)
    times the one the agent sees, a fixed correction a policy can learn (docs/model.md)."""
    env = make_env(5, observation=FULL, rate_obs_scale_deg_s=10.0)  # x_fail + misalignment
    dq = _scipy_dq(15.0, 18.0, 21.0)
    actions = np.random.default_rng(8).uniform(-1, 1, size=(100, 3))
    obs, _, _, _, infos = rollout(env, actions, seed=4)
    assert _same_rotation(infos[0]["perturbation"]["misalignment/misalignment_quat"], dq)
    target = np.array([1.0, 0.0, 0.0])
    for o, i in zip(obs, infos):
        q_true, q_obs = i["attitude_true"], i["attitude_perceived"]
        assert q_obs[0] >= 0.0
        rel = (rot(q_true).inv() * rot(q_obs)).as_quat(scalar_first=True)  # q_true^-1 (x) q_obs
        assert _same_rotation(rel, dq), (rel, dq)
        true_target_body = rot(q_true).inv().apply(target)
        np.testing.assert_allclose(true_target_body, rot(dq).apply(o[7:10]), atol=1e-6)
        np.testing.assert_array_equal(o[:4], q_obs.astype(np.float32))
        np.testing.assert_allclose(o[7:10], rot(q_obs).inv().apply(target), atol=1e-6)  # perceived body frame
        assert _rotation_distance(o[:4], q_true) > np.radians(25)  # the observation is not the truth
        np.testing.assert_allclose(o[4:7], i["rate_true"] / math.radians(10.0), rtol=1e-6, atol=1e-9)


def test_misalignment_leaves_true_dynamics_alone(make_env, rollout):
    actions = np.random.default_rng(9).uniform(-1, 1, size=(200, 3))
    state = {"initial_state": ([0.9, 0.1, -0.3, 0.3], [0.001, -0.002, 0.003])}
    _, r_clean, _, _, i_clean = rollout(make_env(1), actions, seed=1, options=state)
    _, r_mis, _, _, i_mis = rollout(make_env(1, perturbations=["misalignment"]), actions, seed=1, options=state)
    for a, b in zip(i_clean, i_mis):
        np.testing.assert_array_equal(a["attitude_true"], b["attitude_true"])
        np.testing.assert_array_equal(a["rate_true"], b["rate_true"])
        assert a["pointing_error_deg"] == b["pointing_error_deg"]
    assert r_clean == r_mis  # the reward is computed from the truth


# --------------------------------------------------------------------------- all off
def test_experiment1_is_the_clean_simulator(make_env, rollout, spec1, model):
    import mujoco

    actions = np.random.default_rng(12).uniform(-1, 1, size=(200, 3))
    full = {"observation": FULL, "rate_obs_scale_deg_s": 10.0}
    envs = [make_env(1, **full), make_env(1, perturbations=[], **full), make_env(5, perturbations=[], **full),
            make_env(spec=spec1.with_overrides(**full))]
    runs = [rollout(e, actions, seed=21) for e in envs]
    obs0, rew0, term0, _, inf0 = runs[0]
    for obs, rew, term, _, inf in runs[1:]:
        for a, b in zip(obs0, obs):
            np.testing.assert_array_equal(a, b)
        assert rew == rew0 and term == term0
        for a, b in zip(inf0, inf):
            np.testing.assert_array_equal(a["attitude_true"], b["attitude_true"])
    assert envs[0].sim_spec.perturbations == () and len(envs[0].task.perturbations) == 0
    # the observation is the true state
    max_rate = math.radians(10.0)
    target = np.array([1.0, 0.0, 0.0])
    for o, i in zip(obs0, inf0):
        q = i["attitude_true"]
        q_can = -q if q[0] < 0 else q
        assert i["perturbation"] == {}
        np.testing.assert_array_equal(i["attitude_perceived"], q_can)
        np.testing.assert_array_equal(i["rate_measured"], i["rate_true"])
        np.testing.assert_array_equal(i["torque_applied"], i["torque_commanded"])
        np.testing.assert_array_equal(o[:4], q_can.astype(np.float32))
        np.testing.assert_array_equal(o[4:7], (i["rate_true"] / max_rate).astype(np.float32))
        np.testing.assert_allclose(o[7:10], rot(q).inv().apply(target), rtol=0, atol=2e-7)
    # and the true trajectory is raw MuJoCo with ctrl = action * 0.1 N m
    d = mujoco.MjData(model)
    d.qpos[3:7] = inf0[0]["attitude_true"]
    d.qvel[3:6] = inf0[0]["rate_true"]
    mujoco.mj_forward(model, d)
    for a, i in zip(actions, inf0[1:]):
        d.ctrl[:] = a * 0.1
        mujoco.mj_step(model, d, nstep=10)
        np.testing.assert_array_equal(d.qpos[3:7], i["attitude_true"])
        np.testing.assert_array_equal(d.qvel[3:6], i["rate_true"])
