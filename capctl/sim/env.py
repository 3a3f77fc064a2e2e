"""``capctl/CapstoneAttitude-v0``: the CAPSTONE antenna-pointing task as a gymnasium env.

An MJCF file (``models/capstone.xml``) plus this small env, after gymnasium's MuJoCo envs:

* action: ``[-1, 1]^3``, scaled to +-0.1 N m body-frame torques, held for 10 physics steps
  (agent step 0.1 s);
* observation: what the satellite's sensors report (``[env] observation``, see
  :data:`~capctl.sim.observation.OBS_COMPONENTS`), never the truth;
* reward: the paper's Eq. (reward) from the true state; every term is in ``info`` as
  ``reward_<term>`` and they sum to the reward exactly;
* termination when the true body rate exceeds 10 deg/s; truncation at ``max_episode_steps``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from capctl.sim.observation import obs_dim
from capctl.sim.spec import SimSpec
from capctl.sim.task import AttitudeTask, StepResult, sample_training_state

__all__ = ["CapstoneAttitudeEnv"]

DEFAULT_CAMERA = {"distance": 3.0, "elevation": -25.0, "azimuth": 135.0, "lookat": np.zeros(3)}


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.flags.writeable = False
    return a


class CapstoneAttitudeEnv(MujocoEnv):
    """CAPSTONE attitude control under unknown perturbations (see module docstring)."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 10}

    def __init__(self, spec: SimSpec, *, render_mode: str | None = None, width: int = 480, height: int = 480,
                 **overrides: Any) -> None:
        """The env of a resolved ``spec`` (with keyword overrides of its fields). An experiment of
        ``experiments.toml`` by name is :func:`capctl.config.env.experiment_env`'s job (the
        registered entry point of ``capctl/CapstoneAttitude-v0``)."""
        if overrides:
            spec = spec.with_overrides(**overrides)
        #: the simulator's spec (gymnasium's own ``self.spec`` stays its registration record)
        self.sim_spec = spec
        timestep = mujoco.MjModel.from_xml_path(str(spec.model_path)).opt.timestep
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / (timestep * spec.frame_skip)))}
        obs_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim(spec.observation),), dtype=np.float32)
        super().__init__(str(spec.model_path), spec.frame_skip, observation_space=obs_space,
                         render_mode=render_mode, width=width, height=height,
                         default_camera_config=DEFAULT_CAMERA)
        self.model.actuator_ctrlrange[:] = [-spec.max_torque_nm, spec.max_torque_nm]
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.task = AttitudeTask(spec, self.model, [self.data])
        self._rngs = [self.np_random]
        self._steps = 0
        self._perturbation_info: dict[str, np.ndarray] = {}

    # gymnasium's MujocoEnv sets the action space from the actuators' ctrlrange; ours is [-1, 1].
    def _set_action_space(self):
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        return self.action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset; ``options={"initial_state": (quat_wxyz, rate_rad_s)}`` sets the state exactly."""
        gymnasium.Env.reset(self, seed=seed)  # seeds self.np_random; draws nothing (not MujocoEnv's reset)
        self._rngs = [self.np_random]
        options = options or {}
        unknown = set(options) - {"initial_state"}
        if unknown:
            raise ValueError(f"unknown reset option(s): {', '.join(sorted(unknown))}")
        if "initial_state" in options:
            q, w = (np.asarray(x, dtype=float) for x in options["initial_state"])
        else:
            q, w = sample_training_state(self.np_random, self.sim_spec)
        obs = self.task.reset(q[None], w[None], self._rngs)
        self._steps = 0
        self._perturbation_info = {k: _readonly(v[0]) for k, v in self.task.drawn.items()}
        q_t, w_t = self.task.true_state()
        info = self._info(q_t[0], w_t[0], np.zeros(3), np.zeros(3), self.task.pointing_error(q_t)[0])
        if self.render_mode == "human":
            self.render()
        return obs[0], info

    def reset_model(self) -> np.ndarray:  # required by MujocoEnv; reset() above does the work
        q, w = sample_training_state(self.np_random, self.sim_spec)
        return self.task.reset(q[None], w[None], self._rngs)[0]

    def step(self, action):
        r: StepResult = self.task.step(action, self._rngs)
        self._steps += 1
        info = self._info(r.quat[0], r.rate[0], r.torque_commanded[0], r.torque_applied[0], r.alpha[0])
        for name, v in r.terms.items():
            info[f"reward_{name}"] = float(v[0])
        if self.render_mode == "human":
            self.render()
        truncated = self._steps >= self.sim_spec.max_episode_steps
        return r.obs[0], float(r.reward[0]), bool(r.terminated[0]), truncated, info

    def _info(self, q, w, m_cmd, m_app, alpha) -> dict[str, Any]:
        # every array here is made fresh by the task each step, so no copies are needed; the
        # episode's perturbation constants are one read-only dict per episode
        q_meas, w_meas = self.task.last_measured
        return {
            "time_s": self._steps * self.task.dt,
            "attitude_true": q,
            "rate_true": w,
            "attitude_perceived": q_meas[0],
            "rate_measured": w_meas[0],
            "torque_commanded": m_cmd,
            "torque_applied": m_app,
            "pointing_error_deg": math.degrees(alpha),
            "perturbation": self._perturbation_info,
        }
