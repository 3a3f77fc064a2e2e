"""The simulator's spec: everything the env and the batched task need, resolved.

:class:`SimSpec` is plain data (paths absolute, presets expanded), validated on construction;
it knows nothing of ``experiments.toml`` (:mod:`capctl.config` reads the matrix into it). Named
``SimSpec`` rather than ``EnvSpec`` so it never reads as gymnasium's ``EnvSpec`` (the
registration record gymnasium keeps as ``env.spec``): the env holds this one as ``env.sim_spec``.

A run records its spec as a JSON-able dict (:func:`env_spec_to_dict`) and is rebuilt from it
(:func:`env_spec_from_dict`); the dict's keys are the fields' names, so they are part of every
run's identity.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from capctl.errors import ConfigError
from capctl.sim.observation import OBS_COMPONENTS
from capctl.sim.registry import PerturbationSpec
from capctl.sim.rewards import RewardWeights

__all__ = ["SimSpec", "MODELS_DIR", "INITIAL_ATTITUDES", "env_spec_to_dict", "env_spec_from_dict",
           "recorded_env_problem"]

#: the repository's MJCF models (``models/capstone.xml``)
MODELS_DIR = Path(__file__).resolve().parents[2] / "models"

#: initial-attitude distributions: uniform on SO(3) (every run before the field), or with the
#: pointing error uniform in [0, 180] deg (``capctl.sim.task.sample_initial_state``)
INITIAL_ATTITUDES = ("uniform", "uniform_error")


@dataclass(frozen=True)
class SimSpec:
    """Everything the environment needs, resolved (paths absolute, presets expanded)."""

    model_path: Path = MODELS_DIR / "capstone.xml"
    frame_skip: int = 10
    max_torque_nm: float = 0.1
    antenna_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    target_direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    max_rate_deg_s: float = 10.0
    max_episode_steps: int = 1000
    initial_rate_max_deg_s: float = 0.5
    #: observation components, in order (names of :data:`capctl.sim.observation.OBS_COMPONENTS`)
    observation: tuple[str, ...] = ("q_perceived", "rate_measured", "target_body")
    #: the measured rate enters the observation divided by this (deg/s)
    rate_obs_scale_deg_s: float = 10.0
    #: training episodes only: this fraction starts with the antenna within ``init_near_target_max_deg``
    init_near_target_fraction: float = 0.0
    init_near_target_max_deg: float = 30.0
    #: the initial attitudes' distribution, training and evaluation (:data:`INITIAL_ATTITUDES`,
    #: ``capctl.sim.task.sample_initial_state``); recorded only when not ``"uniform"``
    initial_attitude: str = "uniform"
    reward_name: str = "refined"
    reward: RewardWeights = field(default_factory=RewardWeights)
    perturbations: tuple[PerturbationSpec, ...] = ()
    eval_seed: int = 20250701
    eval_states: int = 6
    eval_horizon_s: float = 2500.0

    def __post_init__(self) -> None:
        for f in fields(self):  # every number finite (a run records what it was given: inf means nothing)
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{f.name} must be a finite number, got {v!r}")
        for name in ("antenna_axis", "target_direction"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(a)) for a in v):
                raise ConfigError(f"{name} must be three finite numbers, got {v!r}")
            if math.sqrt(sum(float(a) ** 2 for a in v)) < 1e-9:
                raise ConfigError(f"{name} must not be the zero vector")
        for name in ("frame_skip", "max_episode_steps", "eval_states"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("max_torque_nm", "max_rate_deg_s", "eval_horizon_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.initial_rate_max_deg_s < 0:
            raise ConfigError("initial_rate_max_deg_s must be >= 0")
        bad = [c for c in self.observation if c not in OBS_COMPONENTS]
        if bad or not self.observation or len(set(self.observation)) != len(self.observation):
            raise ConfigError(f"observation must be distinct names from {', '.join(OBS_COMPONENTS)}, "
                              f"got {list(self.observation)!r}")
        if not self.rate_obs_scale_deg_s > 0:
            raise ConfigError("rate_obs_scale_deg_s must be > 0")
        if not 0.0 <= self.init_near_target_fraction <= 1.0:
            raise ConfigError("init_near_target_fraction must be in [0, 1]")
        if not 0.0 < self.init_near_target_max_deg <= 180.0:
            raise ConfigError("init_near_target_max_deg must be in (0, 180]")
        if self.initial_attitude not in INITIAL_ATTITUDES:
            raise ConfigError(f"initial_attitude must be one of {', '.join(map(repr, INITIAL_ATTITUDES))}, "
                              f"got {self.initial_attitude!r}")

    def with_overrides(self, **kw: Any) -> SimSpec:
        """A copy with some fields replaced (unknown names rejected)."""
        known = {f.name for f in fields(self)}
        bad = sorted(set(kw) - known)
        if bad:
            raise ConfigError(f"unknown environment option(s): {', '.join(bad)}; known: {', '.join(sorted(known))}")
        for key in ("antenna_axis", "target_direction"):
            if key in kw:
                kw[key] = tuple(float(a) for a in kw[key])
        if "observation" in kw:
            kw["observation"] = tuple(kw["observation"])
        if "perturbations" in kw:
            kw["perturbations"] = tuple(kw["perturbations"])
            if not all(isinstance(p, PerturbationSpec) for p in kw["perturbations"]):
                raise ConfigError("perturbations must be resolved presets (PerturbationSpec); preset names are "
                                  "the matrix's to resolve (capctl.config.make_env_spec)")
        if "reward" in kw and not isinstance(kw["reward"], RewardWeights):
            raise ConfigError("reward must be RewardWeights; a preset name is the matrix's to resolve "
                              "(capctl.config.make_env_spec)")
        return replace(self, **kw)


# --------------------------------------------------------------------------- records
def env_spec_to_dict(spec: SimSpec) -> dict[str, Any]:
    """A JSON-able record of a resolved env (the model as file name + sha256, not a local path)."""
    d = asdict(spec)
    d["model_path"] = {"file": spec.model_path.name,
                       "sha256": hashlib.sha256(spec.model_path.read_bytes()).hexdigest()}
    d["antenna_axis"] = list(spec.antenna_axis)
    d["target_direction"] = list(spec.target_direction)
    d["observation"] = list(spec.observation)
    d["perturbations"] = [{"name": p.name, "kind": p.kind, "params": {k: (list(v) if isinstance(v, tuple) else v)
                                                                       for k, v in p.params}}
                          for p in spec.perturbations]
    if spec.initial_attitude == "uniform":  # recorded only when set: every run before the field keeps its identity
        del d["initial_attitude"]
    return d


def _recorded_perturbations(records: Iterable[Mapping[str, Any]]) -> tuple[PerturbationSpec, ...]:
    return tuple(PerturbationSpec(name=p["name"], kind=p["kind"],
                                  params=tuple((k, tuple(v) if isinstance(v, list) else v)
                                               for k, v in p["params"].items()))
                 for p in records)


def recorded_env_problem(d: Mapping[str, Any]) -> str | None:
    """Why the env a run recorded must not be rebuilt or reported (:meth:`PerturbationSpec.problem`), or None."""
    for p in _recorded_perturbations(d.get("perturbations") or ()):
        problem = p.problem()
        if problem:
            return problem
    return None


def env_spec_from_dict(d: Mapping[str, Any], model_dir: Path | None = None) -> SimSpec:
    """Rebuild the :class:`SimSpec` a run recorded (the model file must still match its sha256;
    an env with a :func:`recorded_env_problem` is refused)."""
    problem = recorded_env_problem(d)
    if problem:
        raise ConfigError(problem)
    d = dict(d)
    mp = d.pop("model_path")
    path = (model_dir or MODELS_DIR) / mp["file"]
    if not path.exists() or hashlib.sha256(path.read_bytes()).hexdigest() != mp["sha256"]:
        raise ConfigError(f"the model file {path} is missing or differs from the one this run used "
                          f"(sha256 {mp['sha256'][:12]}...)")
    perts = _recorded_perturbations(d.pop("perturbations"))
    reward = RewardWeights(**d.pop("reward"))
    if "observation" in d:  # runs recorded before the field existed used the default
        d["observation"] = tuple(d["observation"])
    return SimSpec(model_path=path, perturbations=perts, reward=reward,
                   antenna_axis=tuple(d.pop("antenna_axis")), target_direction=tuple(d.pop("target_direction")), **d)
