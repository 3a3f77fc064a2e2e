"""The gymnasium env ``capctl/CapstoneAttitude-v0``: API, determinism, info, reward, episode
ends, the fixed evaluation states, configuration errors and the batched evaluator."""

from __future__ import annotations

import math
import re

import gymnasium
import numpy as np
import pytest
from conftest import DEG, pointing_angle
from gymnasium.utils.env_checker import check_env
from scipy.spatial.transform import Rotation

import capctl
from capctl.config import load_matrix, make_env_spec
from capctl.config.env import experiment_env
from capctl.errors import ConfigError
from capctl.evaluation.batch import evaluate_policy, initial_errors_deg
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.observation import obs_dim
from capctl.sim.rewards import TERMS
from capctl.sim.spec import SimSpec
from capctl.sim.task import evaluation_initial_states, evaluation_seeds

pytestmark = pytest.mark.usefixtures("repo_cwd")

ENV_ID = "capctl/CapstoneAttitude-v0"
INFO_KEYS = {"attitude_true", "rate_true", "torque_commanded", "torque_applied", "pointing_error_deg",
             "perturbation"}
REWARD_KEYS = [f"reward_{t}" for t in ("attitude", "control", "worse", "stay", "out_of_bound")]
#: An attitude 3 deg off the target (a 87 deg turn about z brings the +y antenna close to +x).
Q_NEAR = Rotation.from_euler("z", -87.0, degrees=True).as_quat(scalar_first=True)


def _assert_infos_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            _assert_infos_equal(a[k], b[k])
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# --------------------------------------------------------------------------- registration / API
def test_make_without_arguments_is_experiment_1(matrix, spec1):
    assert capctl.ENV_ID == ENV_ID and ENV_ID in gymnasium.registry
    env = gymnasium.make(ENV_ID)
    try:
        assert isinstance(env.unwrapped, CapstoneAttitudeEnv)
        assert env.unwrapped.sim_spec == spec1
        assert env.unwrapped.sim_spec.perturbations == ()
        assert env.unwrapped.sim_spec.reward_name == "refined"
        assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        dim = obs_dim(spec1.observation)
        assert env.observation_space.shape == (dim,) and env.observation_space.dtype == np.float32
        obs, info = env.reset(seed=0)
        assert obs.shape == (dim,) and obs.dtype == np.float32
        assert info["perturbation"] == {}
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float) and terminated is False and truncated is False
    finally:
        env.close()


def test_make_with_experiment_and_overrides(matrix):
    env = gymnasium.make(ENV_ID, experiment=5, reward="previous", max_torque_nm=0.05)
    try:
        s = env.unwrapped.sim_spec
        assert [p.name for p in s.perturbations] == ["x_fail", "misalignment"]
        assert s.reward == matrix.rewards["previous"] and s.max_torque_nm == 0.05
        np.testing.assert_allclose(env.unwrapped.model.actuator_ctrlrange, [[-0.05, 0.05]] * 3)
        env.reset(seed=0)
        *_, info = env.step(np.ones(3))
        np.testing.assert_array_equal(info["torque_commanded"], [0.05] * 3)
    finally:
        env.close()


def test_check_env_passes():
    env = experiment_env()
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_check_env_passes_with_perturbations():
    env = experiment_env(8)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


# --------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("experiment", [1, 8, 10, "11:1e-2"])
def test_same_seed_same_actions_same_trajectory(make_env, rollout, experiment):
    actions = np.random.default_rng(0).uniform(-1, 1, size=(150, 3)).astype(np.float32)
    env = make_env(experiment)
    runs = [rollout(env, actions, seed=123), rollout(make_env(experiment), actions, seed=123),
            rollout(env, actions, seed=123)]  # also the same env reset again
    ref = runs[0]
    for run in runs[1:]:
        for a, b in zip(ref[0], run[0]):
            np.testing.assert_array_equal(a, b)
        assert run[1] == ref[1] and run[2] == ref[2] and run[3] == ref[3]
        for a, b in zip(ref[4], run[4]):
            _assert_infos_equal(a, b)


@pytest.mark.parametrize("experiment", [1, 10])
def test_different_seeds_differ(make_env, rollout, experiment):
    actions = np.zeros((20, 3))
    a = rollout(make_env(experiment), actions, seed=1)
    b = rollout(make_env(experiment), actions, seed=2)
    assert not np.array_equal(a[0][0], b[0][0])
    assert not np.array_equal(a[4][0]["attitude_true"], b[4][0]["attitude_true"])
    assert a[1] != b[1]


def test_reset_samples_uniform_attitude_and_bounded_rate(make_env):
    env = make_env(1, init_near_target_fraction=0.0)
    qs, ws = [], []
    for seed in range(300):
        _, info = env.reset(seed=seed)
        qs.append(info["attitude_true"])
        ws.append(info["rate_true"])
    qs, ws = np.array(qs), np.array(ws)
    np.testing.assert_allclose(np.linalg.norm(qs, axis=1), 1.0, atol=1e-12)
    assert np.all(np.abs(ws) <= 0.5 * DEG)
    assert np.abs(ws).max() > 0.45 * DEG
    # uniform on SO(3): the antenna direction in the inertial frame is uniform on the sphere
    from conftest import rot

    a_inertial = rot(qs).apply([0.0, 1.0, 0.0])
    assert np.abs(a_inertial.mean(axis=0)).max() < 5 / math.sqrt(3 * len(qs))


@pytest.mark.parametrize("dist", ["uniform", "uniform_error"])
def test_initial_attitude_sets_the_pointing_errors_distribution(make_env, dist):
    """``env.initial_attitude``: uniform on SO(3) puts the pointing error's cosine uniform on [-1, 1]
    (6.7 % of starts within 30 deg of the target); ``"uniform_error"`` puts the error itself uniform on
    [0, 180] deg (16.7 % within 30 deg), the roll about the boresight still free. Each fails the other's test."""
    from scipy import stats

    env = make_env(1, init_near_target_fraction=0.0, initial_attitude=dist)
    infos = [env.reset(seed=s)[1] for s in range(2000)]
    errs = np.array([i["pointing_error_deg"] for i in infos])
    assert np.all(np.abs([i["rate_true"] for i in infos]) <= 0.5 * DEG)
    p_cos = stats.kstest((1.0 - np.cos(np.radians(errs))) / 2.0, "uniform").pvalue
    p_err = stats.kstest(errs / 180.0, "uniform").pvalue
    if dist == "uniform":
        assert p_cos > 1e-3 and p_err < 1e-6
    else:
        assert p_err > 1e-3 and p_cos < 1e-6
        qs = np.array([i["attitude_true"] for i in infos[:50]])
        assert np.linalg.svd(qs, compute_uv=False)[2] > 0.5


def test_initial_attitude_is_recorded_only_when_set(matrix, spec1, toml_copy):
    """The default is left out of a run's env record (every stored run keeps its identity); the other
    distribution is recorded, read back, and moves the evaluation states; a bad name is one clear error."""
    from capctl.config import env_spec_from_dict, env_spec_to_dict

    assert spec1.initial_attitude == "uniform" and "initial_attitude" not in env_spec_to_dict(spec1)
    other = spec1.with_overrides(initial_attitude="uniform_error")
    d = env_spec_to_dict(other)
    assert d["initial_attitude"] == "uniform_error" and env_spec_from_dict(d) == other
    assert not np.allclose(evaluation_initial_states(other)[0], evaluation_initial_states(spec1)[0])
    bare = load_matrix(toml_copy([('initial_attitude = "uniform"', "# initial_attitude unset")]))
    assert env_spec_to_dict(bare.env_spec(1)) == env_spec_to_dict(matrix.env_spec(1))
    with pytest.raises(ConfigError, match=r"env\.initial_attitude: expected \"uniform\" or \"uniform_error\""):
        load_matrix(toml_copy([('initial_attitude = "uniform"', 'initial_attitude = "gaussian"')]))
    with pytest.raises(ConfigError, match="initial_attitude must be one of"):
        spec1.with_overrides(initial_attitude="gaussian")


# --------------------------------------------------------------------------- info and reward
def test_info_at_reset_and_every_step(make_env, rollout, spec1):
    env = make_env(8)
    actions = np.random.default_rng(3).uniform(-1, 1, size=(50, 3))
    _, _, _, _, infos = rollout(env, actions, seed=0)
    for k, info in enumerate(infos):
        assert INFO_KEYS <= set(info), INFO_KEYS - set(info)
        assert info["attitude_true"].shape == (4,) and info["rate_true"].shape == (3,)
        assert info["torque_commanded"].shape == (3,) and info["torque_applied"].shape == (3,)
        assert isinstance(info["pointing_error_deg"], float)
        assert isinstance(info["perturbation"], dict) and info["perturbation"]
        assert info["time_s"] == pytest.approx(0.1 * k)
        # the pointing error is the true one
        expected = math.degrees(pointing_angle(info["attitude_true"], spec1.antenna_axis, spec1.target_direction))
        assert info["pointing_error_deg"] == pytest.approx(expected, abs=1e-9)
        if k == 0:
            np.testing.assert_array_equal(info["torque_commanded"], 0.0)
            np.testing.assert_array_equal(info["torque_applied"], 0.0)
            assert not set(REWARD_KEYS) & set(info)
        else:
            assert set(REWARD_KEYS) <= set(info)
            np.testing.assert_array_equal(info["torque_commanded"], actions[k - 1] * 0.1)


@pytest.mark.parametrize("experiment", [1, 2, 5, 8, 9, 10, "11:1e-2", 13])
@pytest.mark.parametrize("reward", ["refined", "previous"])
def test_reward_terms_sum_to_reward_exactly(make_env, experiment, reward):
    assert TERMS == ("attitude", "control", "worse", "stay", "out_of_bound")
    env = make_env(experiment, reward=reward)
    rng = np.random.default_rng(hash((str(experiment), reward)) % 2**32)
    # start near the target so that the stay bonus and the worse penalty both occur
    _, info = env.reset(seed=1, options={"initial_state": (Q_NEAR, [0.0, 0.0, 0.0])})
    assert info["pointing_error_deg"] == pytest.approx(3.0)
    seen = set()
    for _ in range(200):
        _, r, term, _, info = env.step(rng.uniform(-1, 1, size=3))
        total = 0.0
        for key in REWARD_KEYS:  # left to right, in TERMS order
            total = total + info[key]
        assert r == total
        seen.update(k for k in REWARD_KEYS if info[k] != 0.0)
        if term:
            break
    assert {"reward_attitude", "reward_control"} <= seen


def test_reward_terms_are_the_papers_equation(make_env, matrix):
    w = matrix.rewards["refined"]
    env = make_env(1)
    rng = np.random.default_rng(17)
    _, info = env.reset(seed=3, options={"initial_state": (Q_NEAR, [0.0, 0.0, 0.002])})
    alpha_prev = math.radians(info["pointing_error_deg"])
    got = {"worse": 0, "stay": 0, "no_stay": 0}
    for _ in range(300):
        a = rng.uniform(-1, 1, size=3) * rng.choice([0.0, 0.03, 0.1])
        _, r, term, _, info = env.step(a)
        alpha = math.radians(info["pointing_error_deg"])
        m = np.clip(a, -1, 1) * 0.1
        assert info["reward_attitude"] == pytest.approx(math.exp(-alpha / (0.14 * 2 * math.pi)), rel=1e-9)
        assert info["reward_control"] == pytest.approx(-0.5 * np.linalg.norm(m) / (math.sqrt(3) * 0.1), abs=1e-15)
        if abs(alpha - alpha_prev) > 1e-12:  # (the degree round trip blurs exact ties)
            assert info["reward_worse"] == (-w.worse if alpha > alpha_prev else 0.0)
        if abs(alpha - math.radians(5.0)) > 1e-9:
            assert info["reward_stay"] == (w.stay if alpha <= math.radians(5.0) else 0.0)
        assert info["reward_out_of_bound"] == 0.0 and not term
        got["worse"] += info["reward_worse"] != 0
        got["stay"] += info["reward_stay"] != 0
        got["no_stay"] += info["reward_stay"] == 0
        alpha_prev = alpha
    assert all(v > 0 for v in got.values()), got


def test_actions_are_clipped_before_scaling(make_env):
    env = make_env(1)
    env.reset(seed=0)
    *_, info = env.step(np.array([2.0, -3.0, 0.5]))
    np.testing.assert_array_equal(info["torque_commanded"], [0.1, -0.1, 0.05])
    assert info["reward_control"] == pytest.approx(-0.5 * math.sqrt(0.01 + 0.01 + 0.0025) / (math.sqrt(3) * 0.1))


# --------------------------------------------------------------------------- episode ends
@pytest.mark.parametrize(("reward", "penalty"), [("refined", -500.0), ("previous", -25.0)])
def test_terminates_when_true_rate_exceeds_10_deg_s(make_env, reward, penalty):
    env = make_env(1, reward=reward)
    env.reset(seed=0, options={"initial_state": ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])})
    steps = 0
    while steps < 50:
        _, r, term, trunc, info = env.step(np.array([1.0, 0.0, 0.0]))  # full torque on x
        steps += 1
        speed = np.linalg.norm(info["rate_true"])
        assert term == (speed > math.radians(10.0))
        assert not trunc
        if term:
            break
        assert info["reward_out_of_bound"] == 0.0
    assert term, "never terminated"
    assert steps == 9  # 0.1 N m / 0.482 kg m^2 = 1.19 deg/s per 0.1 s step
    assert info["reward_out_of_bound"] == penalty
    assert r == (((info["reward_attitude"] + info["reward_control"]) + info["reward_worse"]) + info["reward_stay"]
                 + info["reward_out_of_bound"])


def test_termination_is_on_the_true_rate_not_the_measured_one(make_env):
    """9.99 deg/s true rate with a 0.1 deg/s gyro bias: never terminates while coasting."""
    env = make_env(9)
    w = np.array([0.0, 0.0, 9.99]) * DEG
    for seed in range(5):
        env.reset(seed=seed, options={"initial_state": ([1.0, 0, 0, 0], w)})
        for _ in range(10):
            _, _, term, _, info = env.step(np.zeros(3))
            assert not term
        assert np.linalg.norm(info["rate_measured"]) != pytest.approx(np.linalg.norm(info["rate_true"]), abs=1e-6)
    env.reset(seed=0, options={"initial_state": ([1.0, 0, 0, 0], np.array([0.0, 0.0, 10.01]) * DEG)})
    _, _, term, _, info = env.step(np.zeros(3))
    assert term and info["reward_out_of_bound"] == -500.0


def test_truncation_at_max_episode_steps(make_env):
    env = make_env(1, max_episode_steps=5)
    assert env.sim_spec.max_episode_steps == 5
    for _ in range(2):  # and again after a reset
        env.reset(seed=0)
        flags = [env.step(np.zeros(3))[3] for _ in range(5)]
        assert flags == [False, False, False, False, True]


def test_truncation_through_gymnasium_make():
    env = gymnasium.make(ENV_ID, max_episode_steps=5)  # gymnasium's TimeLimit takes this keyword
    try:
        env.reset(seed=0)
        assert [env.step(np.zeros(3))[3] for _ in range(5)] == [False] * 4 + [True]
    finally:
        env.close()


def test_default_episode_is_1000_steps(make_env):
    env = make_env(1)
    env.reset(seed=0, options={"initial_state": ([1.0, 0, 0, 0], [0.0, 0, 0])})
    truncs = [env.step(np.zeros(3))[3] for _ in range(1000)]
    assert not any(truncs[:-1]) and truncs[-1]


# --------------------------------------------------------------------------- evaluation states
EVAL_Q0 = np.array([
    [0.43925983627000137, 0.5982352499676934, -0.3565092901042307, -0.5675090378183596],
    [0.38224742708222104, 0.6934178949607791, 0.02863951980187721, 0.610113354502835],
    [0.30342122723986825, 0.3583072994291426, 0.6379874238496516, -0.6103470201825616],
    [0.27909977217112836, 0.1823474323794829, 0.8200228168167741, -0.4652045904529722],
    [0.6380419250636032, -0.41020115959202236, 0.0340829037809892, 0.6507502333463642],
    [0.4981900263572842, 0.6148644253858148, -0.599660149328995, -0.11897958371009677],
])
EVAL_W0 = np.array([
    [0.00066381790484765, -0.00395836920773398, 0.00597964747856288],
    [0.00787698332800896, -0.00229828531962917, 0.00816939944184209],
    [0.00618729811625474, -0.00129218876711269, -0.00346537751029419],
    [0.00833616805321635, -0.00219315001381951, 0.00408960050605335],
    [0.00264872760076919, -0.00842764740578996, 0.00565537063424112],
    [-0.00828345409929064, 0.00234265169921485, 0.00474665640970518],
])


def test_evaluation_initial_states_are_fixed_and_shared(matrix, spec1):
    q0, w0 = evaluation_initial_states(spec1)
    assert q0.shape == (6, 4) and w0.shape == (6, 3)
    np.testing.assert_allclose(q0, EVAL_Q0, rtol=0, atol=1e-14)  # pinned: changing them breaks comparability
    np.testing.assert_allclose(w0, EVAL_W0, rtol=0, atol=1e-16)
    np.testing.assert_allclose(np.linalg.norm(q0, axis=1), 1.0, atol=1e-14)
    assert np.all(q0[:, 0] >= 0) and np.all(np.abs(w0) <= 0.5 * DEG)
    assert len({tuple(q) for q in q0}) == 6
    np.random.seed(0)  # the global numpy state plays no part
    specs = [matrix.env_spec(e.key) for e in matrix.experiments]
    specs += [matrix.env_spec(1, reward="previous", profile="smoke"), matrix.env_spec(10, profile="quick")]
    for s in specs:
        q, w = evaluation_initial_states(s)
        np.testing.assert_array_equal(q, q0)
        np.testing.assert_array_equal(w, w0)
        assert evaluation_seeds(s) == evaluation_seeds(spec1) == [20250702 + i for i in range(6)]
    np.testing.assert_allclose(initial_errors_deg(spec1),
                               [math.degrees(pointing_angle(q, (0, 1, 0), (1, 0, 0))) for q in q0], atol=1e-9)



@pytest.mark.parametrize("experiment", [
    1,
    "misalignment-only",
    "y-dead",
    5,
    8,
    10,
    "11:1e-2",
])
def test_batched_evaluation_matches_single_env(matrix, make_env, pd_for, experiment):
    if experiment == "misalignment-only":
        spec = make_env_spec(1, perturbations=["misalignment"])
    elif experiment == "y-dead":
        from capctl.config import PerturbationSpec

        dead = PerturbationSpec(name="y_dead", kind="torque_failure", params=(("axes", "y"), ("mode", "dead")))
        spec = matrix.env_spec(1).with_overrides(perturbations=(dead,))
    else:
        spec = matrix.env_spec(experiment)
    pd = pd_for(spec)
    res = evaluate_policy(spec, pd, horizon_s=30.0)
    assert res.alpha_deg.shape == (6, 301)
    np.testing.assert_allclose(res.time_s, 0.1 * np.arange(301), atol=1e-12)
    q0, w0 = evaluation_initial_states(spec)
    env = make_env(spec=spec)
    for i, seed in enumerate(evaluation_seeds(spec)):
        obs, info = env.reset(seed=seed, options={"initial_state": (q0[i], w0[i])})
        alpha, ret = [info["pointing_error_deg"]], 0.0
        for _ in range(300):
            obs, r, _, _, info = env.step(pd(obs)[0])
            alpha.append(info["pointing_error_deg"])
            ret += r
        np.testing.assert_allclose(res.alpha_deg[i], alpha, rtol=0, atol=1e-9)
        assert res.returns[i] == pytest.approx(ret, rel=1e-12)
    assert res.alpha_deg[:, 0] == pytest.approx(initial_errors_deg(spec), abs=1e-9)


def test_batched_evaluation_runs_past_the_rate_limit(spec1, make_env):
    """Evaluation is not cut short: a policy that spins the satellite up is run to the horizon and
    the first time the true rate exceeded 10 deg/s is recorded, as the single env terminates."""
    spin = lambda obs: np.tile([1.0, 0.0, 0.0], (len(obs), 1))  # noqa: E731
    res = evaluate_policy(spec1, spin, horizon_s=5.0)
    assert res.alpha_deg.shape == (6, 51)
    q0, w0 = evaluation_initial_states(spec1)
    env = make_env(spec=spec1)
    for i in range(6):
        env.reset(seed=0, options={"initial_state": (q0[i], w0[i])})
        k, term, ret = 0, False, 0.0
        while not term:
            _, r, term, _, _ = env.step(np.array([1.0, 0.0, 0.0]))
            k += 1
            ret += r
        assert res.rate_limit_exceeded_s[i] == pytest.approx(0.1 * k)
        assert 0.5 < res.rate_limit_exceeded_s[i] < 1.0
        # every step from then on pays the out-of-bound penalty
        assert res.returns[i] < ret - 500.0 * (50 - k)


def test_reset_options(make_env):
    env = make_env(1)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"initial_stat": None})
    _, info = env.reset(seed=0, options={"initial_state": ([2.0, 0.0, 0.0, 0.0], [0.01, 0.0, 0.0])})
    np.testing.assert_array_equal(info["attitude_true"], [1.0, 0.0, 0.0, 0.0])  # normalized
    np.testing.assert_array_equal(info["rate_true"], [0.01, 0.0, 0.0])
    assert info["pointing_error_deg"] == pytest.approx(90.0)


def test_seeded_reset_uses_the_seeds_stream_from_its_start(make_env):
    """Experiment 10: the reset observation's gyro noise is the first draw of default_rng(seed)."""
    env = make_env(10)
    seed = 20250702
    _, info = env.reset(seed=seed, options={"initial_state": ([1.0, 0, 0, 0], [0.0, 0, 0])})
    expected = np.random.default_rng(seed).standard_normal(3) * (0.1 * DEG)
    np.testing.assert_allclose(info["rate_measured"], expected, rtol=1e-12)


# --------------------------------------------------------------------------- bad configuration
def test_unknown_perturbation_name():
    with pytest.raises(ConfigError, match=r"unknown perturbation preset\(s\) 'nope'; known: x_fail, "):
        make_env_spec(1, perturbations=["nope"])
    with pytest.raises(ConfigError, match="'nope'"):
        gymnasium.make(ENV_ID, perturbations=["x_fail", "nope"])


def test_negative_sigma_in_toml(toml_copy):
    block = '[perturbations.gyro_noise]           # white noise, sigma 0.1 deg/s, fresh every agent step\n' \
            'kind = "gyro_noise"\nsigma_deg_s = 0.1'
    path = toml_copy([(block, block.replace("sigma_deg_s = 0.1", "sigma_deg_s = -0.1"))])
    line = next(n for n, s in enumerate(path.read_text().splitlines(), 1) if s.startswith("sigma_deg_s = -0.1"))
    with pytest.raises(ConfigError) as exc:
        load_matrix(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}: perturbations.gyro_noise.sigma_deg_s: ")
    assert "expected a number >= 0, got -0.1" in msg


def test_unmodified_toml_copy_loads(toml_copy, matrix):
    m = load_matrix(toml_copy())
    assert [e.key for e in m.experiments] == [e.key for e in matrix.experiments]
    assert m.env_spec(5) == matrix.env_spec(5)


@pytest.mark.parametrize(("edit", "pattern"), [
    (("eval_states = 6 ", 'eval_states = 6\ncolour = "red" '), r"env\.colour: unknown key 'colour'; allowed: "),
    (("[perturbations.x_fail]\n", "[perturbations.x_fail]\nsigma = 1.0\n"),
     r"perturbations\.x_fail\.sigma: unknown key 'sigma'; allowed: axes, description, gamma, kind, mode"),
    (("schema = 1\n", "schema = 1\nextra = 2\n"), r": extra: unknown key 'extra'; allowed: "),
    (("id = 3\n", "id = 3\nseed = 4\n"), r"experiment\[2\]\.seed: unknown key 'seed'"),
])
def test_unknown_key_in_toml(toml_copy, edit, pattern):
    path = toml_copy([edit])
    with pytest.raises(ConfigError, match=pattern) as exc:
        load_matrix(path)
    line = int(re.match(rf"{re.escape(str(path))}:(\d+): ", str(exc.value)).group(1))
    bad_key = re.search(r"unknown key '(\w+)'", str(exc.value)).group(1)
    assert path.read_text().splitlines()[line - 1].startswith(bad_key)  # the message points at the line


@pytest.mark.parametrize("kwargs", [{"antenna_axis": (0, 0, 0)}, {"target_direction": [0.0, 0.0, 0.0]}])
def test_zero_length_axis(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ConfigError, match=f"{name} must not be the zero vector"):
        make_env_spec(1, **kwargs)
    with pytest.raises(ConfigError, match=f"{name} must not be the zero vector"):
        experiment_env(1, **kwargs)
    with pytest.raises(ConfigError, match=f"{name} must not be the zero vector"):
        SimSpec(**{name: (0.0, 0.0, 0.0)})


def test_zero_vector_in_toml(toml_copy):
    path = toml_copy([("antenna_axis = [0.0, 1.0, 0.0]", "antenna_axis = [0.0, 0.0, 0.0]")])
    with pytest.raises(ConfigError, match=r"env\.antenna_axis: must not be the zero vector"):
        load_matrix(path)


def test_unknown_keyword():
    with pytest.raises(ConfigError, match=r"unknown environment option\(s\): bogus; known: .*antenna_axis"):
        make_env_spec(1, bogus=1)
    with pytest.raises(ConfigError, match="bogus"):
        gymnasium.make(ENV_ID, bogus=1)


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"max_episode_steps": 0}, "max_episode_steps must be >= 1"),
    ({"frame_skip": 0}, "frame_skip must be >= 1"),
    ({"max_torque_nm": -0.1}, "max_torque_nm must be > 0"),
    ({"max_rate_deg_s": 0.0}, "max_rate_deg_s must be > 0"),
    ({"initial_rate_max_deg_s": -1.0}, "initial_rate_max_deg_s must be >= 0"),
    ({"antenna_axis": (0.0, 1.0)}, "antenna_axis must be three finite numbers"),
    ({"target_direction": (1.0, float("nan"), 0.0)}, "target_direction must be three finite numbers"),
])
def test_out_of_range_keywords(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        make_env_spec(1, **kwargs)


@pytest.mark.parametrize("key", [99, "99", "11:1e-5", "0"])
def test_unknown_experiment(matrix, key):
    pattern = rf"experiment {re.escape(str(key))} is not in experiments\.toml; known: 1, 2, 3, .*11:1e-2"
    with pytest.raises(ConfigError, match=pattern):
        matrix.env_spec(key)
    with pytest.raises(ConfigError, match=pattern):
        make_env_spec(key)
    with pytest.raises(ConfigError, match=pattern):
        gymnasium.make(ENV_ID, experiment=key)


def test_unknown_reward_preset():
    with pytest.raises(ConfigError, match="reward 'nope' is not in experiments.toml; known: refined, previous"):
        make_env_spec(1, reward="nope")


def test_experiment_keys_resolve(matrix):
    assert matrix.env_spec("11") == matrix.env_spec("11:1e-4") == matrix.env_spec(11)
    assert [p.name for p in matrix.env_spec("11:1e-2").perturbations] == ["gyro_drift_1e-2"]
    assert matrix.experiment(" 5 ").id == 5


# --------------------------------------------------------------------------- regressions
@pytest.mark.parametrize("kwargs", [{"perturbations": ["x_fail"]}, {"reward": "previous"}])
def test_spec_with_named_options_is_not_silently_ignored(matrix, spec1, kwargs):
    try:
        env = experiment_env(spec=spec1, **kwargs)
    except ConfigError:
        return  # refusing the combination is fine too
    try:
        if "perturbations" in kwargs:
            assert env.sim_spec.perturbations == (matrix.perturbations["x_fail"],)
        else:
            assert env.sim_spec.reward == matrix.rewards["previous"]
    finally:
        env.close()


def test_info_reports_every_perturbation(make_env):
    _, info_xz = make_env(1, perturbations=["x_fail", "z_fail"]).reset(seed=0)
    _, info_z = make_env(1, perturbations=["z_fail"]).reset(seed=0)
    assert info_xz["perturbation"].keys() != info_z["perturbation"].keys() or any(
        not np.array_equal(info_xz["perturbation"][k], info_z["perturbation"][k]) for k in info_z["perturbation"])


# --------------------------------------------------------------------------- observation / initial states
FULL = ("q_perceived", "rate_measured", "target_body")


@pytest.mark.parametrize("experiment", [1, 8, 10])
def test_observation_components_and_rate_scale(make_env, experiment):
    """Any subset/order of the components is the full vector's slices; the rate scale divides."""
    full = make_env(experiment, observation=FULL, rate_obs_scale_deg_s=10.0)
    part = make_env(experiment, observation=("target_body", "rate_measured"), rate_obs_scale_deg_s=2.0)
    assert part.observation_space.shape == (6,)
    a = full.reset(seed=3)[0]
    b = part.reset(seed=3)[0]
    for _ in range(5):
        np.testing.assert_allclose(b[:3], a[7:10], rtol=1e-6)
        np.testing.assert_allclose(b[3:], a[4:7] * 5.0, rtol=1e-5)
        act = np.array([0.3, -0.2, 0.1], dtype=np.float32)
        a, b = full.step(act)[0], part.step(act)[0]


def test_pd_is_the_same_controller_under_any_layout(make_env, pd_for, spec1):
    full_spec = spec1.with_overrides(observation=FULL, rate_obs_scale_deg_s=10.0)
    part_spec = spec1.with_overrides(observation=("rate_measured", "target_body"), rate_obs_scale_deg_s=1.0)
    full, part = make_env(spec=full_spec), make_env(spec=part_spec)
    oa, ob = full.reset(seed=5)[0], part.reset(seed=5)[0]
    np.testing.assert_allclose(pd_for(part_spec)(ob), pd_for(full_spec)(oa), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="needs target_body"):
        pd_for(spec1.with_overrides(observation=("q_perceived", "rate_measured")))


def test_near_target_starts_are_uniform_on_the_cap(make_env):
    """fraction 1: every start within the cap, cos(alpha) uniform on it (uniform SO(3) restricted)."""
    from scipy import stats

    env = make_env(1, init_near_target_fraction=1.0, init_near_target_max_deg=30.0)
    errs = np.array([env.reset(seed=s)[1]["pointing_error_deg"] for s in range(400)])
    assert errs.max() <= 30.0 + 1e-9 and errs.min() >= 0.0
    c = np.cos(np.radians(errs))
    lo = math.cos(math.radians(30.0))
    assert stats.kstest((c - lo) / (1.0 - lo), "uniform").pvalue > 1e-3
    # the roll about the boresight is free: the quaternions are spread, not one attitude per error
    qs = np.array([env.reset(seed=s)[1]["attitude_true"] for s in range(50)])
    assert np.linalg.svd(qs, compute_uv=False)[2] > 0.5


def test_near_target_fraction_mixes_and_zero_is_the_old_draw(make_env):
    half = make_env(1, init_near_target_fraction=0.5, init_near_target_max_deg=20.0)
    errs = np.array([half.reset(seed=s)[1]["pointing_error_deg"] for s in range(400)])
    near = (errs <= 20.0).mean()  # uniform starts land in a 20 deg cap with probability 0.03
    assert 0.42 < near < 0.62
    # fraction 0 draws exactly the uniform start, from the episode's own stream
    from gymnasium.utils import seeding

    from capctl.sim.task import sample_initial_state

    zero = make_env(1, init_near_target_fraction=0.0)
    for s in range(5):
        info = zero.reset(seed=s)[1]
        q, w = sample_initial_state(seeding.np_random(s)[0], zero.unwrapped.sim_spec)
        np.testing.assert_allclose(info["attitude_true"], q / np.linalg.norm(q), atol=1e-15)
        np.testing.assert_array_equal(info["rate_true"], w)


def test_evaluation_states_ignore_the_training_start_distribution(spec1):
    a = evaluation_initial_states(spec1.with_overrides(init_near_target_fraction=0.0))
    b = evaluation_initial_states(spec1.with_overrides(init_near_target_fraction=1.0))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_recorded_spec_without_the_new_fields_is_the_old_env(spec1):
    from capctl.config import env_spec_from_dict, env_spec_to_dict

    d = env_spec_to_dict(spec1)
    for k in ("observation", "rate_obs_scale_deg_s", "init_near_target_fraction", "init_near_target_max_deg"):
        d.pop(k)
    old = env_spec_from_dict(d)
    assert old.observation == FULL and old.rate_obs_scale_deg_s == 10.0 and old.init_near_target_fraction == 0.0
    assert env_spec_from_dict(env_spec_to_dict(spec1)) == spec1
