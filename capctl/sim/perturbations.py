"""Perturbations of the paper's section "Perturbations Parameters", as composable pieces.

Each perturbation touches one channel of the loop and nothing else:

* sensor side: the measured body rate (gyro noise, bias, drift) or the perceived attitude
  (misalignment);
* actuator side: the torque the actuators really apply (torque failure / torque noise).

All of them are vectorized over a batch of ``N`` independent satellites and draw from one
``numpy.random.Generator`` per satellite, so satellite ``i`` of a batch sees exactly the same
random numbers as a single environment seeded like it. Units inside: rad, rad/s, N m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from capctl.sim.quaternion import quat_from_euler321, quat_mul

__all__ = [
    "Perturbation",
    "GyroNoise",
    "GyroBias",
    "GyroDrift",
    "TorqueFailure",
    "Misalignment",
    "PerturbationStack",
    "AXES",
]

AXES = {"x": 0, "y": 1, "z": 2}
DEG = math.pi / 180.0
Rngs = Sequence[np.random.Generator]


def _normal3(rngs: Rngs) -> np.ndarray:
    """One standard-normal 3-vector per satellite, shape (N, 3)."""
    return np.stack([r.standard_normal(3) for r in rngs])


class Perturbation:
    """Base class: the identity on every channel. Subclasses override what they touch."""

    name: str = "none"

    def reset(self, rngs: Rngs) -> dict[str, np.ndarray]:
        """Draw the episode's constants; return them (per satellite) for ``info``."""
        return {}

    def measure_rate(self, rate: np.ndarray, rngs: Rngs) -> np.ndarray:
        return rate

    def measure_attitude(self, quat: np.ndarray) -> np.ndarray:
        return quat

    def actuate(self, torque: np.ndarray, rngs: Rngs) -> np.ndarray:
        return torque


@dataclass
class GyroNoise(Perturbation):
    """Gyro white noise, ``omega~ = omega + eps``, ``eps_i ~ N(0, sigma^2)`` fresh each agent step."""

    sigma_deg_s: float = 0.1
    name: str = "gyro_noise"

    def measure_rate(self, rate, rngs):
        return rate + (self.sigma_deg_s * DEG) * _normal3(rngs)


@dataclass
class GyroBias(Perturbation):
    """Constant gyro bias (paper Eq. gyro_bias), ``b_i ~ N(0, sigma_b^2)`` drawn once per episode."""

    sigma_deg_s: float = 0.1
    name: str = "gyro_bias"

    def __post_init__(self) -> None:
        self._bias = np.zeros((1, 3))

    def reset(self, rngs):
        self._bias = (self.sigma_deg_s * DEG) * _normal3(rngs)
        return {"gyro_bias_rad_s": self._bias.copy()}

    def measure_rate(self, rate, rngs):
        return rate + self._bias


@dataclass
class GyroDrift(Perturbation):
    """Gyro drift, the random walk ``db = sigma_b dW`` with ``b(0) = 0`` (paper, Gyroscope Drift).

    ``sigma`` is in deg/s per sqrt(s). The walk advances once per measurement, i.e. every agent
    step of ``dt`` seconds: ``b_k = b_{k-1} + sigma sqrt(dt) n_k``, so ``Var b(t) = sigma^2 t``.
    The reset observation carries ``b(0) = 0``.
    """

    sigma: float = 0.01
    dt: float = 0.1
    name: str = "gyro_drift"

    def __post_init__(self) -> None:
        self._bias = np.zeros((1, 3))
        self._fresh = True

    def reset(self, rngs):
        self._bias = np.zeros((len(rngs), 3))
        self._fresh = True
        return {}

    def measure_rate(self, rate, rngs):
        if self._fresh:  # the reset measurement: b(0) = 0
            self._fresh = False
        else:
            self._bias = self._bias + (self.sigma * DEG * math.sqrt(self.dt)) * _normal3(rngs)
        return rate + self._bias

    @property
    def bias(self) -> np.ndarray:
        """The current drift bias (rad/s), shape (N, 3)."""
        return self._bias


@dataclass
class TorqueFailure(Perturbation):
    """Torque failure on some axes (paper, Torque Failure).

    ``mode="scaled"``: ``M'_i = xi_i M_i`` with ``xi_i ~ U[gamma, 1]``, drawn every control step
    (``redraw="step"``, the paper's silence read as a fluctuating actuator) or once per episode
    (``redraw="episode"``: a constant, unknown loss of gain, drawn at reset and reported in ``info``).
    ``mode="dead"``: ``M'_i = 0``. On all three axes with a mild ``gamma`` this is the paper's
    three-axis torque noise (experiment 8).
    """

    MODES: ClassVar[tuple[str, ...]] = ("scaled", "dead")
    REDRAWS: ClassVar[tuple[str, ...]] = ("step", "episode")  # the first is the default

    axes: tuple[int, ...] = (0,)
    gamma: float = 0.1
    mode: str = "scaled"
    redraw: str = REDRAWS[0]
    name: str = "torque_failure"

    def __post_init__(self) -> None:
        if self.mode not in self.MODES:
            raise ValueError(f"torque failure mode must be 'scaled' or 'dead', not {self.mode!r}")
        if self.redraw not in self.REDRAWS or (self.redraw == "episode" and self.mode != "scaled"):
            raise ValueError(f"torque failure redraw must be 'step', or 'episode' with mode 'scaled', "
                             f"not {self.redraw!r} with mode {self.mode!r}")
        self._mask = np.zeros(3, dtype=bool)
        self._mask[list(self.axes)] = True
        self._idx = np.flatnonzero(self._mask)
        self._xi = np.ones((1, len(self._idx)))

    def _draw(self, rngs) -> np.ndarray:
        k = len(self._idx)
        return np.stack([r.uniform(self.gamma, 1.0, size=k) for r in rngs])

    def reset(self, rngs):
        n = len(rngs)
        drawn = {
            "torque_failure_axes": np.tile(self._mask, (n, 1)),
            "torque_failure_gamma": np.full(n, self.gamma if self.mode == "scaled" else 0.0),
        }
        if self.redraw == "episode":  # the step mode draws nothing here, so its random streams stay as they were
            self._xi = self._draw(rngs)
            drawn["torque_failure_xi"] = self._xi.copy()
        return drawn

    def actuate(self, torque, rngs):
        out = np.array(torque, dtype=float, copy=True)
        if self.mode == "dead":
            out[:, self._idx] = 0.0
        else:
            out[:, self._idx] *= self._draw(rngs) if self.redraw == "step" else self._xi
        return out


@dataclass
class Misalignment(Perturbation):
    """Constant attitude-sensor misalignment (paper Eq. q' = dq (x) q), dq from 3-2-1 Euler offsets.

    ``euler_321_deg = (phi, theta, psi)``: roll about x, pitch about y, yaw about z, applied in
    the 3-2-1 order (yaw first).

    ``frame="body"`` (the paper's, translated): the sensor (or the antenna structure) is rotated
    in the body, so the perceived attitude is ``q' = q (x) dq`` in this package's Hamilton
    convention, ``R(q') = R(q) R(dq)``. The paper writes ``dq (x) q`` in the scalar-last
    (Shuster) product of its kinematics, whose order is the reverse of Hamilton's: the same
    rotation. The target the agent sees in the body frame is then ``R(dq)^T`` times the true one, a
    fixed, learnable correction (``docs/model.md``).

    ``frame="inertial"``: ``q' = dq (x) q``, what capctl did before issue 17: the agent sees the
    body-frame image of a fixed inertial direction 27.4 deg off the target, and the true error is
    not a function of the 6-float observation. Kept as the negative control of the observability
    test; the matrix refuses it.
    """

    euler_321_deg: tuple[float, float, float] = (15.0, 18.0, 21.0)
    frame: str = "body"
    name: str = "misalignment"

    def __post_init__(self) -> None:
        if self.frame not in ("body", "inertial"):
            raise ValueError(f"misalignment frame must be 'body' or 'inertial', not {self.frame!r}")
        phi, theta, psi = (a * DEG for a in self.euler_321_deg)
        self.dq = quat_from_euler321(phi, theta, psi)

    def reset(self, rngs):
        return {"misalignment_quat": np.tile(self.dq, (len(rngs), 1))}

    def measure_attitude(self, quat):
        return quat_mul(quat, self.dq) if self.frame == "body" else quat_mul(self.dq, quat)


class PerturbationStack(Perturbation):
    """Several perturbations applied in order; with none it is the clean simulator exactly."""

    name = "stack"

    def __init__(self, items: Sequence[Perturbation] = ()) -> None:
        self.items = list(items)
        self._rate = [p for p in self.items if type(p).measure_rate is not Perturbation.measure_rate]
        self._att = [
            p for p in self.items if type(p).measure_attitude is not Perturbation.measure_attitude
        ]
        self._act = [p for p in self.items if type(p).actuate is not Perturbation.actuate]

    def reset(self, rngs):
        drawn: dict[str, np.ndarray] = {}
        for p in self.items:  # keys are "<preset name>/<constant>": two of one kind stay apart
            drawn.update({f"{p.name}/{k}": v for k, v in p.reset(rngs).items()})
        return drawn

    def measure_rate(self, rate, rngs):
        for p in self._rate:
            rate = p.measure_rate(rate, rngs)
        return rate

    def measure_attitude(self, quat):
        for p in self._att:
            quat = p.measure_attitude(quat)
        return quat

    def actuate(self, torque, rngs):
        for p in self._act:
            torque = p.actuate(torque, rngs)
        return torque

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)
