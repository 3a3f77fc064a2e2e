"""Batched evaluation from the fixed initial states over the experiment's horizon T.

All six initial states step together: one physics state per satellite, one vectorized pass of
perturbations / reward per agent step, and one policy call for the whole batch, so a SAC policy
costs one batched forward pass per step instead of six ``predict`` calls. The metrics come from
the true pointing error; the policy sees only the perturbed observation. An episode is not cut
short in evaluation: if the true rate exceeds the limit the run goes on to T and the first time
it happened is recorded (``rate_limit_exceeded_s``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from capctl.evaluation.metrics import average, trace_metrics
from capctl.sim.spec import SimSpec
from capctl.sim.task import AttitudeTask, evaluation_initial_states, evaluation_seeds, load_model

__all__ = ["EvaluationResult", "evaluate_policy", "Policy"]

Policy = Callable[[np.ndarray], np.ndarray]  # obs (N, D) -> actions (N, 3) in [-1, 1]


@dataclass
class EvaluationResult:
    """Traces and metrics of one evaluation."""

    time_s: np.ndarray  # (K+1,)
    alpha_deg: np.ndarray  # (N, K+1) true pointing error
    per_state: list[dict[str, float]]
    rate_limit_exceeded_s: list[float | None]
    returns: np.ndarray  # (N,) sum of the env reward over the horizon
    initial_quat: np.ndarray
    initial_rate: np.ndarray
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def mean(self) -> dict[str, float]:
        return average(self.per_state)

    @property
    def n_steps(self) -> int:
        return (self.alpha_deg.shape[1] - 1) * self.alpha_deg.shape[0]


def evaluate_policy(spec: SimSpec, policy: Policy, horizon_s: float | None = None,
                    progress: Callable[[int, int], None] | None = None) -> EvaluationResult:
    """Run ``policy`` from the spec's evaluation initial states for ``horizon_s`` (default T)."""
    import time

    t_wall = time.perf_counter()
    horizon = spec.eval_horizon_s if horizon_s is None else horizon_s
    model = load_model(spec)
    q0, w0 = evaluation_initial_states(spec)
    n = len(q0)
    task = AttitudeTask(spec, model, [mujoco.MjData(model) for _ in range(n)])
    rngs = [np.random.default_rng(s) for s in evaluation_seeds(spec)]
    steps = int(round(horizon / task.dt))
    alpha = np.empty((n, steps + 1))
    obs = task.reset(q0, w0, rngs)
    alpha[:, 0] = task.pointing_error(task.true_state()[0])
    exceeded: list[float | None] = [None] * n
    returns = np.zeros(n)
    every = max(1, steps // 100)
    for k in range(1, steps + 1):
        r = task.step(policy(obs), rngs)
        obs = r.obs
        alpha[:, k] = r.alpha
        returns += r.reward
        if r.terminated.any():
            for i in np.flatnonzero(r.terminated):
                if exceeded[i] is None:
                    exceeded[i] = k * task.dt
        if progress is not None and (k % every == 0 or k == steps):
            progress(k, steps)
    alpha_deg = np.degrees(alpha)
    per_state = [trace_metrics(a) for a in alpha_deg]
    return EvaluationResult(
        time_s=np.arange(steps + 1) * task.dt,
        alpha_deg=alpha_deg,
        per_state=per_state,
        rate_limit_exceeded_s=exceeded,
        returns=returns,
        initial_quat=q0,
        initial_rate=w0,
        wall_s=time.perf_counter() - t_wall,
    )


def initial_errors_deg(spec: SimSpec) -> np.ndarray:
    """The true pointing error of each evaluation initial state (deg)."""
    model = load_model(spec)
    task = AttitudeTask(spec, model, [mujoco.MjData(model)])
    q0, _ = evaluation_initial_states(spec)
    return np.degrees(task.pointing_error(q0))


