"""The paper's metrics on hand-made traces, and the PD (rate-command) baseline on the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import rot

from capctl.evaluation.batch import evaluate_policy
from capctl.evaluation.metrics import METRICS, THRESHOLD_DEG, average, trace_metrics
from capctl.sim.quaternion import quat_from_euler321

pytestmark = pytest.mark.usefixtures("repo_cwd")


# --------------------------------------------------------------------------- metrics
def test_trace_metrics_by_hand():
    m = trace_metrics(np.array([0.0, 5.0, 10.0, 15.0]))
    assert set(m) == set(METRICS) and THRESHOLD_DEG == 10.0
    assert m["rms_deg"] == pytest.approx(math.sqrt((0 + 25 + 100 + 225) / 4))
    assert m["duty_cycle"] == 0.75  # 10 deg itself counts as inside
    assert m["max_deg"] == 15.0 and m["min_deg"] == 0.0


def test_trace_metrics_duty_cycle_and_threshold():
    th = np.concatenate((np.full(30, 50.0), np.linspace(9.0, 0.0, 70)))  # 30 % outside, then inside
    m = trace_metrics(th)
    assert m["duty_cycle"] == pytest.approx(0.70)
    assert m["max_deg"] == 50.0 and m["min_deg"] == 0.0
    assert trace_metrics(th, threshold_deg=60.0)["duty_cycle"] == 1.0
    assert trace_metrics(th, threshold_deg=-1.0)["duty_cycle"] == 0.0
    assert trace_metrics(np.array([12.5]))["rms_deg"] == 12.5
    assert trace_metrics(np.array([3.0, 4.0]))["rms_deg"] == pytest.approx(math.sqrt(12.5))
    assert trace_metrics([20.0, 0.0, 20.0, 0.0])["duty_cycle"] == 0.5  # plain lists are fine


def test_trace_metrics_constant_trace():
    m = trace_metrics(np.full(1000, 7.0))
    assert m == {"rms_deg": pytest.approx(7.0), "duty_cycle": 1.0, "max_deg": 7.0, "min_deg": 7.0}


@pytest.mark.parametrize("bad", [np.array([]), np.zeros((2, 3)), np.float64(3.0)])
def test_trace_metrics_rejects_bad_traces(bad):
    with pytest.raises(ValueError, match="non-empty 1-D"):
        trace_metrics(bad)


def test_average_over_states():
    rows = [trace_metrics(np.array([0.0, 20.0])), trace_metrics(np.array([4.0, 4.0])),
            trace_metrics(np.array([30.0, 30.0]))]
    avg = average(rows)
    assert set(avg) == set(METRICS)
    assert avg["duty_cycle"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert avg["rms_deg"] == pytest.approx((math.sqrt(200.0) + 4.0 + 30.0) / 3)
    assert avg["max_deg"] == pytest.approx((20 + 4 + 30) / 3)
    assert avg["min_deg"] == pytest.approx((0 + 4 + 30) / 3)


# --------------------------------------------------------------------------- PD baseline
def test_pd_controller_law(spec1, pd_for, inertia):
    # the 10-float layout, rate / 10 deg/s (the PD reads any layout; this test writes this one)
    pd = pd_for(spec1.with_overrides(observation=("q_perceived", "rate_measured", "target_body"),
                                     rate_obs_scale_deg_s=10.0))
    a = np.array([0.0, 1.0, 0.0])
    obs = np.zeros((4, 10))
    obs[0, 7:10] = a  # on target, at rest: no torque
    obs[1, 7:10] = a
    obs[1, 4:7] = [0.05, 0.0, 0.0]  # on target, 0.5 deg/s about x: damp it
    obs[2, 7:10] = [1.0, 0.0, 0.0]  # 90 deg off: turn about a x t = -z at the 6 deg/s cap
    obs[3, 7:10] = -a  # exactly behind: still turns (about a fixed perpendicular axis)
    act = pd(obs)
    assert act.shape == (4, 3) and np.all(np.abs(act) <= 1.0)
    np.testing.assert_array_equal(act[0], 0.0)
    np.testing.assert_allclose(act[1], [-inertia[0] * math.radians(0.5) / 0.1, 0, 0], atol=1e-12)
    w_cmd = math.radians(6.0) * np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(act[2], np.clip(inertia * w_cmd / 0.1, -1, 1), atol=1e-12)
    assert np.linalg.norm(act[3]) > 0.5 and abs(act[3] @ a) < 1e-12
    np.testing.assert_array_equal(pd(obs[2]), act[2:3])  # a single observation works too


def _evaluate_pd(spec, pd, horizon_s):
    """Run the batched evaluation; in a clean experiment the observation's rate is the true rate,
    so the wrapper also records the largest true rate the policy ever saw."""
    from capctl.sim.observation import obs_slices

    seen = {"max_rate": 0.0}
    rate = obs_slices(spec.observation)["rate_measured"]

    def policy(obs):
        seen["max_rate"] = max(seen["max_rate"], float(np.linalg.norm(obs[:, rate], axis=1).max()))
        return pd(obs)

    res = evaluate_policy(spec, policy, horizon_s=horizon_s)
    return res, seen["max_rate"] * spec.rate_obs_scale_deg_s


def test_pd_points_the_antenna_within_300_s(spec1, pd_for):
    res, max_rate_deg_s = _evaluate_pd(spec1, pd_for(spec1), horizon_s=300.0)
    assert res.alpha_deg.shape == (6, 3001)
    assert np.all(res.alpha_deg[:, 0] > 30.0)  # every state starts well off target
    assert np.all(res.alpha_deg[:, -1] < THRESHOLD_DEG), res.alpha_deg[:, -1]
    assert np.all(res.alpha_deg[:, -1000:] < THRESHOLD_DEG)  # and stays there for the last 100 s
    assert res.rate_limit_exceeded_s == [None] * 6
    assert max_rate_deg_s < 10.0
    assert np.all(res.returns > 0)
    # the result's metrics are the metric functions of its own traces
    for i in range(6):
        assert res.per_state[i] == trace_metrics(res.alpha_deg[i])
    assert res.mean == average(res.per_state)


@pytest.mark.slow
def test_pd_duty_cycle_over_the_full_horizon(spec1, pd_for):
    assert spec1.eval_horizon_s == 2500.0
    res, max_rate_deg_s = _evaluate_pd(spec1, pd_for(spec1), horizon_s=None)  # T = 2500 s
    assert res.alpha_deg.shape == (6, 25001)
    duty = [m["duty_cycle"] for m in res.per_state]
    assert min(duty) >= 0.95, duty
    assert res.rate_limit_exceeded_s == [None] * 6
    assert max_rate_deg_s < 10.0
    assert res.mean["duty_cycle"] >= 0.95


def test_pd_under_misalignment_points_off_by_the_misalignment(matrix, pd_for):
    """Experiment 5 (x failure + 3-2-1 misalignment 15/18/21 deg, body frame): the PD trusts the
    perceived attitude, so it settles where the *perceived* antenna R(q) R(dq) a is on target. The
    true antenna R(q) a is then off by the angle between a and R(dq) a, 21.50 deg here: well
    outside 10 deg (the inertial-frame product of capctl before issue 17 gave 27.39 deg)."""
    spec = matrix.env_spec(5)
    res = evaluate_policy(spec, pd_for(spec), horizon_s=300.0)
    dq = quat_from_euler321(*np.radians([15.0, 18.0, 21.0]))
    a = np.array(spec.antenna_axis, float)
    expected = math.degrees(math.acos(float(rot(dq).apply(a) @ a)))
    assert expected == pytest.approx(21.498, abs=1e-3)
    final = res.alpha_deg[:, -1]
    np.testing.assert_allclose(final, expected, atol=0.5)
    assert np.all(final > 2 * THRESHOLD_DEG)
    assert res.mean["duty_cycle"] < 0.05
    assert res.rate_limit_exceeded_s == [None] * 6
