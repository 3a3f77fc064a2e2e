"""Evaluations by name: the baseline controllers (and, later, trained policies)."""

from __future__ import annotations

from collections.abc import Callable

from capctl.control.pd import RateCommandController
from capctl.errors import UserError
from capctl.evaluation.batch import EvaluationResult, evaluate_policy
from capctl.sim.spec import SimSpec
from capctl.sim.task import load_model

__all__ = ["make_controller", "evaluate_controller"]


def make_controller(spec: SimSpec, name: str) -> RateCommandController:
    """A baseline controller for the spec: it knows the nominal inertia and the antenna axis."""
    if name != "pd":
        raise UserError(f"unknown controller {name!r}; known: pd")
    model = load_model(spec)
    return RateCommandController(
        inertia=tuple(float(x) for x in model.body_inertia[1]),
        antenna_axis=spec.antenna_axis,
        max_torque_nm=spec.max_torque_nm,
        obs_rate_scale_deg_s=spec.rate_obs_scale_deg_s,
        observation=spec.observation,
    )


def evaluate_controller(spec: SimSpec, name: str, progress: Callable[[int, int], None] | None = None
                        ) -> EvaluationResult:
    """Evaluate a baseline controller from the six initial states over the spec's T."""
    return evaluate_policy(spec, make_controller(spec, name).act, progress=progress)
