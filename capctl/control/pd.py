"""A classical baseline: saturated rate-command (quaternion-feedback / rate-damping) control.

The "traditional techniques" the paper sets learned control against. It acts only on what the
satellite's sensors report (the observation vector): the target direction in the perceived body
frame and the measured rate. The commanded body rate points along the eigen-axis that turns the
antenna onto the target, proportional to the perceived pointing error and capped well below the
10 deg/s limit; the torque is ``J k_d (omega_cmd - omega_meas)`` clipped to the actuator limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from capctl.sim.observation import obs_slices
from capctl.sim.quaternion import cross

__all__ = ["RateCommandController"]


@dataclass
class RateCommandController:
    """Batched controller: ``act(obs (N, D)) -> actions (N, 3)`` in ``[-1, 1]``.

    Parameters are the nominal inertia ``J`` (kg m^2, the paper's diag(0.482, 1.094, 1.100)),
    the body antenna axis, the torque limit, the observation's layout and rate scale (the
    ``[env]`` fields ``observation`` and ``rate_obs_scale_deg_s``), and the gains:
    ``kp`` (1/s, commanded rate per radian of error), ``kd`` (1/s, rate-loop bandwidth) and the
    rate cap (deg/s).
    """

    inertia: tuple[float, float, float]
    antenna_axis: tuple[float, float, float]
    max_torque_nm: float = 0.1
    obs_rate_scale_deg_s: float = 10.0
    observation: tuple[str, ...] = ("q_perceived", "rate_measured", "target_body")
    kp: float = 0.15
    kd: float = 1.0
    rate_cap_deg_s: float = 6.0

    def __post_init__(self) -> None:
        self._J = np.asarray(self.inertia, dtype=float)
        a = np.asarray(self.antenna_axis, dtype=float)
        self._a = a / np.linalg.norm(a)
        # a fixed axis perpendicular to the antenna, used when the target is exactly behind it
        helper = np.eye(3)[int(np.argmin(np.abs(self._a)))]
        p = np.cross(self._a, helper)
        self._perp = p / np.linalg.norm(p)
        self._rate_scale = math.radians(self.obs_rate_scale_deg_s)
        self._cap = math.radians(self.rate_cap_deg_s)
        missing = {"rate_measured", "target_body"} - set(self.observation)
        if missing:
            raise ValueError(f"the PD controller needs {', '.join(sorted(missing))} in the observation")
        offsets = obs_slices(tuple(self.observation))
        self._w_slice, self._t_slice = offsets["rate_measured"], offsets["target_body"]

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.atleast_2d(np.asarray(obs, dtype=float))
        w_meas = obs[:, self._w_slice] * self._rate_scale
        t_b = obs[:, self._t_slice]
        e = cross(np.broadcast_to(self._a, t_b.shape), t_b)
        s = np.sqrt((e * e).sum(axis=-1))
        theta = np.arctan2(s, t_b @ self._a)
        axis = np.where((s > 1e-9)[:, None], e / np.maximum(s, 1e-12)[:, None], self._perp)
        w_cmd = np.minimum(self.kp * theta, self._cap)[:, None] * axis
        torque = self._J * self.kd * (w_cmd - w_meas)
        return np.clip(torque / self.max_torque_nm, -1.0, 1.0)

    __call__ = act
