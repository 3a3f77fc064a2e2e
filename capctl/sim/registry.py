"""The perturbation kinds by name, and the named presets built from them.

A kind (``"gyro_noise"``, ``"torque_failure"``...) is registered once with the parameters it
takes (type, required or not, the range that means something physically) and a builder that turns
them into a fresh :class:`~capctl.sim.perturbations.Perturbation`. A :class:`PerturbationSpec` is
one named preset: a kind and its parameters, in the units the matrix writes them in. Whoever
reads presets (the TOML reader of :mod:`capctl.config`, a recorded run) looks kinds up here;
nothing here reads a file.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

from capctl.errors import ConfigError
from capctl.sim.perturbations import (
    AXES,
    GyroBias,
    GyroDrift,
    GyroNoise,
    Misalignment,
    Perturbation,
    TorqueFailure,
)

__all__ = ["Param", "PerturbationKind", "PERTURBATIONS", "register_perturbation", "perturbation_kind",
           "PerturbationSpec"]


class Param(NamedTuple):
    """One parameter of a kind: its type(s), whether it is required, and the values that mean something.

    ``default`` (optional parameters only) is the value the kind's builder takes when the parameter is
    absent: a preset that writes it out is read as one that leaves it out, so the parameter is
    recorded only when set to something else and every run recorded before it existed keeps its
    identity (``capctl.config.load_matrix``)."""

    types: type | tuple[type, ...]
    required: bool
    check: Callable[[Any], bool]
    expect: str  # the meaningful values, in words ("a number >= 0")
    default: Any = None


@dataclass(frozen=True)
class PerturbationKind:
    """A registered kind: its parameters, its builder and (optionally) why a recorded preset is unusable."""

    name: str
    params: Mapping[str, Param]
    #: ``(preset name, parameters, agent step in s) -> a fresh perturbation``
    build: Callable[[str, Mapping[str, Any], float], Perturbation]
    #: ``(preset name, parameters) -> why such a preset must not be simulated, or None``
    problem: Callable[[str, Mapping[str, Any]], str | None] | None = None


#: kind name -> :class:`PerturbationKind`, in registration order
PERTURBATIONS: dict[str, PerturbationKind] = {}


def register_perturbation(kind: PerturbationKind) -> PerturbationKind:
    """Add a kind to :data:`PERTURBATIONS` (a name is registered once)."""
    if kind.name in PERTURBATIONS:
        raise ValueError(f"perturbation kind {kind.name!r} is already registered")
    PERTURBATIONS[kind.name] = kind
    return kind


def perturbation_kind(name: str) -> PerturbationKind:
    """The registered kind ``name``; a :class:`ConfigError` naming the known ones otherwise."""
    try:
        return PERTURBATIONS[name]
    except KeyError:
        raise ConfigError(f"unknown perturbation kind {name!r}; known: {', '.join(PERTURBATIONS)}") from None


@dataclass(frozen=True)
class PerturbationSpec:
    """A named perturbation preset: its ``kind`` and parameters (the matrix's units)."""

    name: str
    kind: str
    params: tuple[tuple[str, Any], ...] = ()

    def problem(self) -> str | None:
        """Why this preset (typically one a run recorded) must not be simulated, or None
        (the kind's own rule: see the misalignment's below)."""
        kind = PERTURBATIONS.get(self.kind)
        return kind.problem(self.name, dict(self.params)) if kind is not None and kind.problem else None

    def build(self, agent_dt: float) -> Perturbation:
        """The runtime perturbation object (a fresh one: they hold per-episode state)."""
        problem = self.problem()
        if problem:
            raise ConfigError(problem)
        return perturbation_kind(self.kind).build(self.name, dict(self.params), agent_dt)


# --------------------------------------------------------------------------- the paper's kinds
def _nonneg(v: float) -> bool:
    return v >= 0


_SIGMA = Param((int, float), True, _nonneg, "a number >= 0")


def _misalignment_problem(name: str, p: Mapping[str, Any]) -> str | None:
    """A misalignment recorded without its ``frame`` is the inertial-frame product of capctl
    before issue 17 (``q' = dq (x) q`` in Hamilton form): under the 6-float observation the true
    error is not a function of what the agent sees, so such runs are invalid; they are never
    rebuilt, resumed or reported (``docs/model.md``)."""
    if p.get("frame") is None:
        return (f"perturbation {name!r} is a misalignment recorded without its frame: the "
                "inertial-frame product of capctl before the body-frame fix (issue 17), whose true error "
                "the agent cannot observe; runs recorded with it are invalid: train them again")
    return None


_REDRAW_DEFAULT = TorqueFailure.REDRAWS[0]


def _torque_failure_problem(name: str, p: Mapping[str, Any]) -> str | None:
    """``redraw`` says when the scaled mode's factor is drawn; a dead axis has none."""
    if p.get("redraw", _REDRAW_DEFAULT) != _REDRAW_DEFAULT and p.get("mode") != "scaled":
        return (f"perturbation {name!r}: redraw = {p['redraw']!r} applies to mode = \"scaled\" only "
                f"(a {p.get('mode')!r} axis has no factor to draw)")
    return None


register_perturbation(PerturbationKind(
    "gyro_noise", {"sigma_deg_s": _SIGMA},
    lambda name, p, dt: GyroNoise(sigma_deg_s=p["sigma_deg_s"], name=name)))
register_perturbation(PerturbationKind(
    "gyro_bias", {"sigma_deg_s": _SIGMA},
    lambda name, p, dt: GyroBias(sigma_deg_s=p["sigma_deg_s"], name=name)))
register_perturbation(PerturbationKind(
    "gyro_drift", {"sigma_deg_s_sqrt_s": _SIGMA},
    lambda name, p, dt: GyroDrift(sigma=p["sigma_deg_s_sqrt_s"], dt=dt, name=name)))
register_perturbation(PerturbationKind(
    "torque_failure",
    {
        "axes": Param(str, True, lambda s: bool(s) and set(s) <= set("xyz") and len(set(s)) == len(s),
                      'axis letters such as "x", "yz" or "xyz"'),
        "mode": Param(str, True, lambda s: s in TorqueFailure.MODES, '"scaled" or "dead"'),
        "gamma": Param((int, float), False, lambda g: 0 <= g <= 1, "a number in [0, 1]"),
        # when xi is drawn: every control step (the default, every run before the field) or once per episode
        "redraw": Param(str, False, lambda s: s in TorqueFailure.REDRAWS, '"step" or "episode"',
                        default=_REDRAW_DEFAULT),
    },
    lambda name, p, dt: TorqueFailure(axes=tuple(AXES[a] for a in p["axes"]), gamma=p.get("gamma", 0.0),
                                      mode=p["mode"], redraw=p.get("redraw", _REDRAW_DEFAULT), name=name),
    problem=_torque_failure_problem))
register_perturbation(PerturbationKind(
    "misalignment",
    {
        "euler_321_deg": Param(list, True, lambda v: len(v) == 3 and all(isinstance(a, (int, float)) for a in v),
                               "three numbers [phi, theta, psi] in degrees"),
        # required, so no run records a misalignment without saying which product it used; only the
        # body frame is observable (the inertial one is the pre-fix bug: docs/model.md)
        "frame": Param(str, True, lambda s: s == "body",
                       '"body" (the sensor rotated in the body: q\' = q (x) dq in Hamilton form, docs/model.md)'),
    },
    lambda name, p, dt: Misalignment(euler_321_deg=tuple(p["euler_321_deg"]), frame=p["frame"], name=name),
    problem=_misalignment_problem))
