"""The paper's quantitative metrics (section "Quantitative Evaluation Metrics").

Pure functions of the true pointing-error trace ``theta(t)`` in degrees, sampled uniformly every
agent step from t = 0 to T (so the time integrals are sample means):

* duty cycle  ``P_in = (1/T) int 1[theta <= 10 deg] dt``
* RMS error   ``sqrt((1/T) int theta^2 dt)``
* max / min   ``max theta``, ``min theta``

The paper reports each averaged over the six initial states (:func:`average`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["METRICS", "THRESHOLD_DEG", "trace_metrics", "average"]

THRESHOLD_DEG = 10.0
METRICS = ("rms_deg", "duty_cycle", "max_deg", "min_deg")


def trace_metrics(theta_deg: np.ndarray, threshold_deg: float = THRESHOLD_DEG) -> dict[str, float]:
    """The four metrics of one trace (1-D array of degrees)."""
    th = np.asarray(theta_deg, dtype=float)
    if th.ndim != 1 or th.size == 0:
        raise ValueError("theta_deg must be a non-empty 1-D trace")
    return {
        "rms_deg": float(np.sqrt(np.mean(th * th))),
        "duty_cycle": float(np.mean(th <= threshold_deg)),
        "max_deg": float(th.max()),
        "min_deg": float(th.min()),
    }


def average(per_state: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Mean of each metric over initial states, as the paper's tables report."""
    rows = list(per_state)
    return {m: float(np.mean([r[m] for r in rows])) for m in METRICS}
