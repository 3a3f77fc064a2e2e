"""The loop around the physics, for a batch of N satellites.

:class:`AttitudeTask` is shared by the gymnasium env (N = 1) and the batched evaluator (N = 6):
it applies the actuator perturbations to the commanded torque, steps MuJoCo, reads the true
state, forms what the satellite's own sensors report, and computes the true pointing error,
termination and reward terms. Named quantities come out; raw MuJoCo arrays stay in here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from capctl.sim.observation import OBS_COMPONENTS, obs_dim
from capctl.sim.perturbations import PerturbationStack
from capctl.sim.quaternion import FixedVectorRotation, canonical, quat_mul, random_quaternion
from capctl.sim.rewards import PointingReward
from capctl.sim.spec import SimSpec

__all__ = ["AttitudeTask", "StepResult", "OBS_COMPONENTS", "obs_dim", "load_model", "sample_initial_state",
           "sample_training_state", "evaluation_initial_states", "evaluation_seeds"]


def load_model(spec: SimSpec) -> mujoco.MjModel:
    """The MJCF model, with the actuator limit set from the spec."""
    model = mujoco.MjModel.from_xml_path(str(spec.model_path))
    model.actuator_ctrlrange[:] = [-spec.max_torque_nm, spec.max_torque_nm]
    return model


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def sample_initial_state(rng: np.random.Generator, spec: SimSpec) -> tuple[np.ndarray, np.ndarray]:
    """An initial state of the task: the attitude from ``spec.initial_attitude``, the body rate
    uniform per axis in ``[-initial_rate_max, initial_rate_max]``.

    * ``"uniform"`` (the default): uniform on SO(3), so the antenna direction is uniform on the
      sphere and the pointing error ``alpha`` has density ``sin(alpha) / 2`` (few states start near
      the target or opposite it).
    * ``"uniform_error"``: ``alpha`` uniform in [0, 180] deg, the tilt's azimuth and the roll about
      the target uniform (:func:`attitude_with_error`): as many starts within 30 deg of the target
      as opposite it.
    """
    if spec.initial_attitude == "uniform_error":
        q = attitude_with_error(rng, _unit(spec.antenna_axis), _unit(spec.target_direction),
                                rng.uniform(0.0, math.pi))
    else:
        q = random_quaternion(rng)
    rate_max = math.radians(spec.initial_rate_max_deg_s)
    w = rng.uniform(-rate_max, rate_max, size=3)
    return q, w


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.concatenate(([math.cos(angle / 2)], math.sin(angle / 2) * axis))


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit vector ``v``."""
    p = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
    return p / np.linalg.norm(p)


def _shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    c = float(a @ b)
    axis = np.cross(a, b)
    if np.linalg.norm(axis) < 1e-12:
        if c > 0:
            return np.array([1.0, 0.0, 0.0, 0.0])
        return _axis_angle(_perpendicular(a), math.pi)
    return _axis_angle(axis, math.atan2(np.linalg.norm(axis), c))


def sample_near_target(rng: np.random.Generator, antenna: np.ndarray, target: np.ndarray,
                       max_error_rad: float) -> np.ndarray:
    """An attitude whose pointing error is at most ``max_error_rad``: uniform SO(3) conditioned on it.

    The antenna direction is uniform on the spherical cap around the target (``cos alpha``
    uniform), the roll about it uniform; ``q`` maps body to inertial (``R(q) a`` is the antenna).
    """
    cos_a = rng.uniform(math.cos(max_error_rad), 1.0)
    return attitude_with_error(rng, antenna, target, math.acos(min(1.0, cos_a)))


def attitude_with_error(rng: np.random.Generator, antenna: np.ndarray, target: np.ndarray,
                        alpha: float) -> np.ndarray:
    """An attitude whose pointing error is exactly ``alpha`` (rad): the antenna tilted from the
    target by ``alpha`` at a uniform azimuth, with a uniform roll about the target."""
    phi = rng.uniform(0.0, 2.0 * math.pi)
    roll = rng.uniform(0.0, 2.0 * math.pi)
    q_align = _shortest_arc(antenna, target)  # R a = t
    q_roll = _axis_angle(target, roll)  # about the inertial target: keeps R a = t
    # the tilt axis: a unit vector perpendicular to the target, at azimuth phi about it
    p = _perpendicular(target)
    q_tilt = _axis_angle(math.cos(phi) * p + math.sin(phi) * np.cross(target, p), alpha)
    return quat_mul(q_tilt, quat_mul(q_roll, q_align))


def sample_training_state(rng: np.random.Generator, spec: SimSpec) -> tuple[np.ndarray, np.ndarray]:
    """A training episode's initial state: :func:`sample_initial_state`, except that a fraction
    ``init_near_target_fraction`` of episodes start within ``init_near_target_max_deg``.

    With the fraction at 0 this draws exactly what :func:`sample_initial_state` draws (the
    evaluation states never use it).
    """
    if spec.init_near_target_fraction > 0.0 and rng.uniform() < spec.init_near_target_fraction:
        rate_max = math.radians(spec.initial_rate_max_deg_s)
        q = sample_near_target(rng, _unit(spec.antenna_axis), _unit(spec.target_direction),
                               math.radians(spec.init_near_target_max_deg))
        return q, rng.uniform(-rate_max, rate_max, size=3)
    return sample_initial_state(rng, spec)


def evaluation_initial_states(spec: SimSpec) -> tuple[np.ndarray, np.ndarray]:
    """The fixed evaluation initial states (``eval_states`` of them, from ``eval_seed``).

    They depend only on the seed, the count, the initial-rate range and the initial-attitude
    distribution, so every experiment and controller is evaluated from the same six states.
    """
    rng = np.random.default_rng(spec.eval_seed)
    qs, ws = zip(*(sample_initial_state(rng, spec) for _ in range(spec.eval_states)))
    return np.stack(qs), np.stack(ws)


def evaluation_seeds(spec: SimSpec) -> list[int]:
    """The seed of each evaluation episode's perturbation RNG (state i: ``eval_seed + 1 + i``)."""
    return [spec.eval_seed + 1 + i for i in range(spec.eval_states)]


@dataclass
class StepResult:
    """One agent step of a batch: arrays with a leading axis of N."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    terms: dict[str, np.ndarray]
    alpha: np.ndarray  # true pointing error, rad
    quat: np.ndarray  # true attitude (w, x, y, z)
    rate: np.ndarray  # true body rate, rad/s
    torque_commanded: np.ndarray
    torque_applied: np.ndarray


class AttitudeTask:
    """Perturbed sensing, actuation, reward and termination around N MuJoCo states."""

    def __init__(self, spec: SimSpec, model: mujoco.MjModel, datas: Sequence[mujoco.MjData]) -> None:
        self.spec = spec
        self.model = model
        self.datas = list(datas)
        self.n = len(self.datas)
        self.perturbations = PerturbationStack(
            [p.build(agent_dt=model.opt.timestep * spec.frame_skip) for p in spec.perturbations]
        )
        self.reward_fn = PointingReward(spec.reward, spec.max_torque_nm)
        self.antenna = np.asarray(spec.antenna_axis, float) / np.linalg.norm(spec.antenna_axis)
        self.target = np.asarray(spec.target_direction, float) / np.linalg.norm(spec.target_direction)
        self.max_rate = math.radians(spec.max_rate_deg_s)
        self._rate_obs_scale = math.radians(spec.rate_obs_scale_deg_s)
        self.dt = model.opt.timestep * spec.frame_skip
        self._target_in_body = FixedVectorRotation(self.target, inverse=True)
        ax = self.antenna
        self._antenna_skew_t = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]]).T
        self._alpha_prev = np.zeros(self.n)
        self._cache: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
        self.drawn: dict[str, np.ndarray] = {}

    # -- state access -------------------------------------------------------------------------
    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """True attitude (N, 4) and body rate (N, 3, rad/s)."""
        q = np.array([d.qpos[3:7] for d in self.datas])
        w = np.array([d.qvel[3:6] for d in self.datas])
        return q, w

    def set_state(self, quats: np.ndarray, rates: np.ndarray) -> None:
        for d, q, w in zip(self.datas, quats, rates):
            mujoco.mj_resetData(self.model, d)
            d.qpos[3:7] = q / np.linalg.norm(q)
            d.qvel[3:6] = w
            mujoco.mj_forward(self.model, d)

    def pointing_error(self, quats: np.ndarray) -> np.ndarray:
        """True angle (rad) between the body antenna axis and the inertial target."""
        t_b = self._target_in_body(quats)  # angle(R a, t) = angle(a, R^T t)
        self._cache = (quats, t_b)
        s = t_b @ self._antenna_skew_t  # a x t_b
        return np.arctan2(np.sqrt((s * s).sum(axis=-1)), t_b @ self.antenna)

    def observe(self, quats: np.ndarray, rates: np.ndarray, rngs) -> np.ndarray:
        """The observation vector from the perceived state (``spec.observation``, see
        :data:`~capctl.sim.observation.OBS_COMPONENTS`)."""
        q_att = self.perturbations.measure_attitude(quats)
        w_meas = self.perturbations.measure_rate(rates, rngs)
        cached_q, cached_t = self._cache
        # R(q)^T t is quadratic in q, so the sign of q does not matter; reuse the true-frame
        # value when the attitude sensor is unperturbed (the same array came back)
        tgt_b = cached_t if q_att is cached_q else self._target_in_body(q_att)
        q_meas = canonical(q_att)
        self._last_measured = (q_meas, w_meas)
        parts = {"q_perceived": q_meas, "rate_measured": w_meas / self._rate_obs_scale, "target_body": tgt_b}
        return np.concatenate([parts[c] for c in self.spec.observation], axis=-1).astype(np.float32)

    @property
    def last_measured(self) -> tuple[np.ndarray, np.ndarray]:
        """The perceived attitude and measured rate behind the last observation."""
        return self._last_measured

    # -- episode --------------------------------------------------------------------------------
    def reset(self, quats: np.ndarray, rates: np.ndarray, rngs) -> np.ndarray:
        """Set the initial states, draw the episode's perturbation constants, observe."""
        self.set_state(quats, rates)
        self.drawn = self.perturbations.reset(rngs)
        q, w = self.true_state()
        self._alpha_prev = self.pointing_error(q)
        return self.observe(q, w, rngs)

    def step(self, actions: np.ndarray, rngs) -> StepResult:
        """Hold the (perturbed) torque for ``frame_skip`` physics steps; observe and score."""
        a = np.minimum(np.maximum(np.asarray(actions, dtype=float).reshape(self.n, 3), -1.0), 1.0)
        m_cmd = a * self.spec.max_torque_nm
        m_app = self.perturbations.actuate(m_cmd, rngs)
        for d, m in zip(self.datas, m_app):
            d.ctrl[:] = m
            mujoco.mj_step(self.model, d, nstep=self.spec.frame_skip)
        q, w = self.true_state()
        alpha = self.pointing_error(q)
        terminated = (w * w).sum(axis=-1) > self.max_rate**2
        terms = self.reward_fn.terms(alpha, self._alpha_prev, m_cmd, terminated)
        reward = PointingReward.total(terms)
        self._alpha_prev = alpha
        obs = self.observe(q, w, rngs)
        return StepResult(obs, reward, terminated, terms, alpha, q, w, m_cmd, m_app)


