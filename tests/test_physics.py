"""Real MuJoCo against an independent integration of the rigid-body equations.

Reference: ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10, atol 1e-12) of

    J w_dot = -w x (J w) + M          (Euler's equations, body frame)
    q_dot   = 0.5 q (x) (0, w)        (Hamilton product, q rotates body -> inertial)

with the paper's J = diag(0.482, 1.094, 1.100). The Hamilton product here is written out by
hand and nothing from ``capctl.sim.quaternion`` is used, so a convention error in either the
model or the package would show up.

Errors measured on this machine (MuJoCo 4.0.1, RK4, dt = 0.01 s; max over samples every 1 s;
"reference" is the rtol 1e-10 solution, whose own error is ~1e-9 rad on the fast cases):

* torque-free near the intermediate axis, 200 s:        attitude 6e-14 rad, rate 8e-16 rad/s
* +-0.005 N m alternating every 10 s, |w| <= 6.1 deg/s: attitude 2e-14 rad, rate 4e-16 rad/s
* +-0.02 N m random every 10 s, |w| <= 91 deg/s:        attitude 1.5e-9 rad, rate 6e-10 rad/s
* +-0.1 N m alternating every 10 s, |w| <= 112 deg/s:   attitude 3.5e-8 rad, rate 7e-10 rad/s
* the env (frame_skip 10), 100 s of +-0.02 N m actions: attitude 2e-10 rad, rate 8e-12 rad/s
* torque-free conservation over 200 s: |dH|/|H| 1.6e-14, |dE|/E 1.2e-14, | |q| - 1 | 1e-15

The tolerances below sit about 10x above those numbers where the rtol 1e-10 reference itself is
the limit, and about 1000x above the round-off-level ones: tight enough that a wrong frame, a
swapped inertia, a wrong sign or another integrator (Euler, implicitfast) fails by far.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import DEG, J_PAPER, rot, rotation_angle_between
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.usefixtures("repo_cwd")

PHYSICS_DT = 0.01
SAMPLE_S = 1.0


# --------------------------------------------------------------------------- reference
def hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    return np.concatenate(([pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)))


def _rhs(torque: np.ndarray):
    def f(_t, y):
        q, w = y[:4], y[4:]
        w_dot = (torque - np.cross(w, J_PAPER * w)) / J_PAPER
        q_dot = 0.5 * hamilton(q, np.concatenate(([0.0], w)))
        return np.concatenate((q_dot, w_dot))

    return f


def reference(q0, w0, torques, segment_s, sample_s=SAMPLE_S):
    """Reference states at every ``sample_s`` over ``len(torques)`` segments of constant torque.

    Returns (times, quats (K, 4), rates (K, 3)), excluding t = 0.
    """
    y = np.concatenate((np.asarray(q0, float), np.asarray(w0, float)))
    n_per = int(round(segment_s / sample_s))
    times, qs, ws = [], [], []
    for k, m in enumerate(np.asarray(torques, float)):
        rhs = _rhs(m)
        for j in range(n_per):  # one call per sample: exact step end points, no dense-output interpolation
            sol = solve_ivp(rhs, (0.0, sample_s), y, method="DOP853", rtol=1e-10, atol=1e-12)
            assert sol.success, sol.message
            y = sol.y[:, -1]
            times.append(k * segment_s + (j + 1) * sample_s)
            qs.append(y[:4] / np.linalg.norm(y[:4]))
            ws.append(y[4:].copy())
    return np.array(times), np.array(qs), np.array(ws)


def mujoco_run(model, q0, w0, torques, segment_s, sample_s=SAMPLE_S):
    """MuJoCo states at every ``sample_s``, with ``ctrl`` held at each torque for a segment."""
    d = mujoco.MjData(model)
    d.qpos[3:7] = q0
    d.qvel[3:6] = w0
    mujoco.mj_forward(model, d)
    steps = int(round(sample_s / model.opt.timestep))
    n_per = int(round(segment_s / sample_s))
    qs, ws = [], []
    for m in np.asarray(torques, float):
        d.ctrl[:] = m
        for _ in range(n_per):
            mujoco.mj_step(model, d, nstep=steps)
            qs.append(d.qpos[3:7].copy())
            ws.append(d.qvel[3:6].copy())
    return np.array(qs), np.array(ws), d


def errors(q_mj, w_mj, q_ref, w_ref) -> tuple[float, float]:
    att = rotation_angle_between(q_mj, q_ref)
    rate = np.abs(w_mj - w_ref).max(axis=1)
    return float(att.max()), float(rate.max())


# --------------------------------------------------------------------------- the model itself
def test_model_is_the_papers_rigid_body(model):
    """The reference only means something if the model is the body it describes."""
    assert model.opt.timestep == PHYSICS_DT
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert model.nq == 7 and model.nv == 6 and model.nu == 3
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_allclose(model.body_inertia[1], J_PAPER, rtol=0, atol=1e-15)
    np.testing.assert_allclose(model.body_iquat[1], [1, 0, 0, 0], atol=1e-15)  # principal = body axes
    np.testing.assert_allclose(model.body_ipos[1], 0.0, atol=1e-15)
    assert np.all(model.opt.gravity == 0.0)
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-0.1, 0.1]] * 3)
    np.testing.assert_array_equal(model.actuator_gear[:, :6], np.hstack((np.zeros((3, 3)), np.eye(3))))


# --------------------------------------------------------------------------- (a) torque-free tumbling
TUMBLE_W0 = np.array([0.5, 8.0, 0.5]) * DEG  # mostly along the intermediate axis y
TUMBLE_Q0 = Rotation.from_euler("xyz", [10.0, 20.0, 30.0], degrees=True).as_quat(scalar_first=True)


def test_torque_free_tumbling_matches_reference(model):
    torques = np.zeros((1, 3))
    t, q_ref, w_ref = reference(TUMBLE_Q0, TUMBLE_W0, torques, segment_s=200.0)
    q_mj, w_mj, _ = mujoco_run(model, TUMBLE_Q0, TUMBLE_W0, torques, segment_s=200.0)
    assert t[-1] == pytest.approx(200.0) and len(t) == 200
    # the case really is the intermediate-axis instability: the rate leaves y for z
    assert np.abs(w_ref[:, 2]).max() > 5.0 * DEG
    assert np.abs(w_ref[:, 1]).min() < 2.0 * DEG
    att, rate = errors(q_mj, w_mj, q_ref, w_ref)
    print(f"torque-free 200 s: attitude error {att:.3e} rad, rate error {rate:.3e} rad/s")
    assert att < 1e-10
    assert rate < 1e-12


# --------------------------------------------------------------------------- (b) torque sequences
def _envelope_torques() -> np.ndarray:
    """20 segments of 10 s, each axis uniform in +-0.005 N m, each followed by its negative:
    the rates stay inside the task's 10 deg/s envelope."""
    base = np.random.default_rng(5).uniform(-0.005, 0.005, size=(10, 3))
    out = np.empty((20, 3))
    out[0::2], out[1::2] = base, -base
    return out


def _random_walk_torques() -> np.ndarray:
    """20 segments of 10 s, each axis uniform in +-0.02 N m (rates wander up to ~90 deg/s)."""
    return np.random.default_rng(7).uniform(-0.02, 0.02, size=(20, 3))


def _full_scale_torques() -> np.ndarray:
    """20 segments of 10 s at up to the +-0.1 N m limit, each followed by its negative
    (rates up to ~110 deg/s)."""
    base = np.random.default_rng(11).uniform(-0.1, 0.1, size=(10, 3))
    out = np.empty((20, 3))
    out[0::2], out[1::2] = base, -base
    return out


@pytest.mark.parametrize(
    ("torques", "att_tol", "rate_tol"),
    [
        pytest.param(_envelope_torques(), 1e-10, 1e-12, id="pm0.005Nm-envelope"),
        pytest.param(_random_walk_torques(), 1e-8, 5e-9, id="pm0.02Nm-random-walk"),
        pytest.param(_full_scale_torques(), 3e-7, 5e-9, id="pm0.1Nm-alternating"),
    ],
)
def test_piecewise_constant_torques_match_reference(model, torques, att_tol, rate_tol):
    assert np.abs(torques).max() <= 0.1
    q0 = np.array([0.9, -0.1, 0.3, 0.2])
    q0 /= np.linalg.norm(q0)
    w0 = np.array([0.2, -0.3, 0.1]) * DEG
    _, q_ref, w_ref = reference(q0, w0, torques, segment_s=10.0)
    q_mj, w_mj, _ = mujoco_run(model, q0, w0, torques, segment_s=10.0)
    assert len(q_mj) == 200  # 200 s
    assert np.abs(w_ref).max() > 3.0 * DEG  # the torques do move the body
    att, rate = errors(q_mj, w_mj, q_ref, w_ref)
    print(f"torques <= {np.abs(torques).max():.3f} N m, rates <= {np.abs(w_ref).max() / DEG:.1f} deg/s, 200 s: "
          f"attitude error {att:.3e} rad, rate error {rate:.3e} rad/s")
    assert att < att_tol
    assert rate < rate_tol


def test_env_loop_matches_reference(make_env):
    """The gymnasium env (action scaling, frame_skip, ctrl) follows the same reference."""
    env = make_env(1)
    actions = np.random.default_rng(3).uniform(-0.2, 0.2, size=(10, 3))  # +-0.02 N m, 10 s each
    q0 = np.array([0.5, 0.5, -0.5, 0.5])
    w0 = np.array([0.3, -0.4, 0.2]) * DEG
    env.reset(seed=0, options={"initial_state": (q0, w0)})
    q_env, w_env = [], []
    for a in actions:
        for _ in range(100):
            *_, info = env.step(a)
        q_env.append(info["attitude_true"])
        w_env.append(info["rate_true"])
        assert info["time_s"] == pytest.approx(10.0 * len(q_env))
        np.testing.assert_array_equal(info["torque_applied"], a * 0.1)
    _, q_ref, w_ref = reference(q0, w0, actions * 0.1, segment_s=10.0, sample_s=10.0)
    att, rate = errors(np.array(q_env), np.array(w_env), q_ref, w_ref)
    print(f"env 100 s: attitude error {att:.3e} rad, rate error {rate:.3e} rad/s")
    assert att < 1e-8
    assert rate < 1e-9


# --------------------------------------------------------------------------- (c) conservation
def test_torque_free_conserves_momentum_and_energy(model):
    J = J_PAPER
    d = mujoco.MjData(model)
    d.qpos[3:7] = TUMBLE_Q0
    d.qvel[3:6] = TUMBLE_W0
    mujoco.mj_forward(model, d)

    def h_inertial():
        return rot(d.qpos[3:7]).apply(J * d.qvel[3:6])

    def energy():
        w = d.qvel[3:6]
        return 0.5 * w @ (J * w)

    h0, e0 = h_inertial(), energy()
    dh = de = dnorm = 0.0
    w_start = d.qvel[3:6].copy()
    for _ in range(2000):  # 200 s, checked every 0.1 s
        mujoco.mj_step(model, d, nstep=10)
        dh = max(dh, np.linalg.norm(h_inertial() - h0) / np.linalg.norm(h0))
        de = max(de, abs(energy() - e0) / e0)
        dnorm = max(dnorm, abs(np.linalg.norm(d.qpos[3:7]) - 1.0))
    print(f"200 s torque-free: |dH|/|H| {dh:.3e}, |dE|/E {de:.3e}, | |q| - 1 | {dnorm:.3e}")
    assert np.linalg.norm(d.qvel[3:6] - w_start) > 5.0 * DEG  # body rates did change a lot...
    assert dh < 1e-11  # ...but the inertial momentum did not
    assert de < 1e-11
    assert dnorm < 1e-12
    np.testing.assert_array_equal(d.qvel[:3], 0.0)  # no translation appears


# --------------------------------------------------------------------------- actuators
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("m", [0.1, -0.07])
def test_actuator_torque_is_body_frame(model, axis, m):
    """From rest at a tilted attitude, ``ctrl[i] = M`` for one step gives ``dw_i = M / J_i dt`` in
    the body frame; the inertial momentum grows by ``R(q0) e_i M dt`` (not ``e_i M dt``)."""
    q0 = Rotation.from_euler("zyx", [40.0, -25.0, 60.0], degrees=True).as_quat(scalar_first=True)
    d = mujoco.MjData(model)
    d.qpos[3:7] = q0
    mujoco.mj_forward(model, d)
    d.ctrl[:] = 0.0
    d.ctrl[axis] = m
    mujoco.mj_step(model, d)
    expected = np.zeros(3)
    expected[axis] = m / J_PAPER[axis] * PHYSICS_DT
    np.testing.assert_allclose(d.qvel[3:6], expected, rtol=0, atol=1e-18 + 1e-12 * abs(expected[axis]))
    np.testing.assert_array_equal(d.qvel[:3], 0.0)
    e = np.zeros(3)
    e[axis] = 1.0
    h = rot(d.qpos[3:7]).apply(J_PAPER * d.qvel[3:6])
    np.testing.assert_allclose(h, rot(q0).apply(e) * m * PHYSICS_DT, rtol=0, atol=1e-15)
    # and the body turned about its own axis i by 0.5 * alpha * dt^2
    turned = rot(q0).inv() * rot(d.qpos[3:7])
    np.testing.assert_allclose(turned.as_rotvec(), 0.5 * expected * PHYSICS_DT, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_actuator_torque_while_tumbling(model, axis):
    """With the body already spinning, the torque's effect (with minus without) is still
    ``M / J_i dt`` on body axis i, to first order in dt."""
    w0 = np.array([2.0, -3.0, 1.5]) * DEG
    q0 = np.array([0.8, 0.2, -0.4, 0.4])
    q0 /= np.linalg.norm(q0)
    rates = []
    for m in (0.0, 0.1):
        d = mujoco.MjData(model)
        d.qpos[3:7] = q0
        d.qvel[3:6] = w0
        mujoco.mj_forward(model, d)
        d.ctrl[axis] = m
        mujoco.mj_step(model, d)
        rates.append(d.qvel[3:6].copy())
    dw = rates[1] - rates[0]
    expected = np.zeros(3)
    expected[axis] = 0.1 / J_PAPER[axis] * PHYSICS_DT
    # cross-coupling through w x J w is O(|w| dt) relative to the direct effect: < 1e-3 here
    np.testing.assert_allclose(dw, expected, rtol=0, atol=1e-3 * expected[axis])
    assert math.isclose(dw[axis], expected[axis], rel_tol=1e-4)
