"""Reward functions, computed from the true state (paper Eq. reward).

One class covers both rewards the paper compares: the *refined* reward of Eq. (reward) and a
reconstruction of the *previous* reward of Peng & Bai (2023), which the paper does not print
(see ``docs/choices.md``). Each term is returned separately so the env can expose it in
``info`` as ``reward_<term>``; the reward is their sum, in the order of :data:`TERMS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RewardWeights", "PointingReward", "TERMS"]

TERMS = ("attitude", "control", "worse", "stay", "out_of_bound")


@dataclass(frozen=True)
class RewardWeights:
    """Scalers s1..s5 and shape constants of the paper's Eq. (reward).

    Defaults are the refined reward: s1 = 1, s2 = 0.5, s3 = 1.0, s4 = 9, s5 = 500, attitude
    scale 0.14 * 2 pi (alpha in rad), stay bonus inside 5 deg.
    """

    attitude: float = 1.0
    control: float = 0.5
    worse: float = 1.0
    stay: float = 9.0
    out_of_bound: float = 500.0
    attitude_scale_rad: float = 0.14 * 2.0 * math.pi
    stay_threshold_deg: float = 5.0


class PointingReward:
    """The reward terms of Eq. (reward), vectorized over a batch.

    * attitude     ``s1 exp(-alpha_t / (0.14 2 pi))``
    * control      ``-s2 ||M_t|| / ||M_max||`` (commanded torque, the agent's own choice)
    * worse        ``-s3`` if ``alpha_t > alpha_{t-1}``
    * stay         ``+s4`` if ``alpha_t <= 5 deg``
    * out_of_bound ``-s5`` if the episode terminates (true ``|omega| > 10 deg/s``)
    """

    def __init__(self, weights: RewardWeights, max_torque_nm: float) -> None:
        self.w = weights
        self._m_max_norm = math.sqrt(3.0) * max_torque_nm
        self._stay_rad = math.radians(weights.stay_threshold_deg)

    def terms(
        self,
        alpha: np.ndarray,
        alpha_prev: np.ndarray,
        torque_commanded: np.ndarray,
        terminated: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Each term for a batch; ``alpha`` in rad, torques (N, 3) in N m."""
        w = self.w
        # bool * float: the indicator terms without np.where (the env's hot path)
        return {
            "attitude": w.attitude * np.exp(alpha * (-1.0 / w.attitude_scale_rad)),
            "control": (-w.control / self._m_max_norm) * np.sqrt((torque_commanded * torque_commanded).sum(axis=-1)),
            "worse": (alpha > alpha_prev) * -w.worse,
            "stay": (alpha <= self._stay_rad) * w.stay,
            "out_of_bound": np.asarray(terminated, dtype=bool) * -w.out_of_bound,
        }

    @staticmethod
    def total(terms: dict[str, np.ndarray]) -> np.ndarray:
        """The reward: the terms summed in :data:`TERMS` order."""
        out = terms[TERMS[0]]
        for name in TERMS[1:]:
            out = out + terms[name]
        return out
