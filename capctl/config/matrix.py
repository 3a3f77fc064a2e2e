"""The parsed matrix (:class:`Matrix`) and where it is read from (:func:`default_matrix_path`).

:meth:`Matrix.env_spec` resolves an experiment (its perturbation presets, the reward, a profile's
overrides) into the simulator's :class:`~capctl.sim.spec.SimSpec`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from capctl.config.specs import AlgoSpec, ExperimentSpec, ImitationSpec, ProfileSpec
from capctl.errors import ConfigError
from capctl.sim.registry import PerturbationSpec
from capctl.sim.rewards import RewardWeights
from capctl.sim.spec import SimSpec

__all__ = ["Matrix", "REPO_ROOT", "default_matrix_path"]

REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Matrix:
    """The parsed ``experiments.toml``."""

    path: Path
    env: SimSpec
    rewards: Mapping[str, RewardWeights]
    perturbations: Mapping[str, PerturbationSpec]
    algorithms: Mapping[str, AlgoSpec]
    profiles: Mapping[str, ProfileSpec]
    experiments: tuple[ExperimentSpec, ...]
    imitation: ImitationSpec = field(default_factory=ImitationSpec)

    def imitation_for(self, profile: str) -> ImitationSpec:
        """The imitation settings with the profile's overrides applied."""
        p = self.profile(profile)
        kw = {k: getattr(p, k) for k in ("rollout_episodes", "gen_train_timesteps", "demo_batch_size", "bc_epochs")
              if getattr(p, k) is not None}
        return replace(self.imitation, **kw)

    def experiment(self, key: str | int) -> ExperimentSpec:
        """Look up ``"2"``, ``2`` or ``"11:1e-3"``; a clear error for anything else."""
        text = str(key).strip()
        for e in self.experiments:
            if text == e.key or (e.is_default_variant and text == f"{e.id}:{e.variant}"):
                return e
        ids = sorted({e.key for e in self.experiments}, key=_natural)
        raise ConfigError(f"experiment {text} is not in {self.path.name}; known: {', '.join(ids)}")

    def budget(self, exp: str | int, profile: str) -> int:
        """An experiment's budget (expert and GAIL learner steps) under a profile
        (:meth:`ProfileSpec.budget`: its own ``experiment_timesteps`` entry, else the profile's)."""
        e = self.experiment(exp)
        return self.profile(profile).budget(e.timesteps, e.key)

    def profile(self, name: str) -> ProfileSpec:
        if name not in self.profiles:
            raise ConfigError(f"profile {name!r} is not in {self.path.name}; known: {', '.join(self.profiles)}")
        return self.profiles[name]

    def algorithm(self, name: str) -> AlgoSpec:
        if name not in self.algorithms:
            raise ConfigError(f"algorithm {name!r} is not in {self.path.name}; known: {', '.join(self.algorithms)}")
        return self.algorithms[name]

    def env_spec(self, key: str | int, *, reward: str | None = None, profile: str | None = None,
                 eval_horizon_s: float | None = None) -> SimSpec:
        """The resolved environment for an experiment (and optionally a reward / profile)."""
        exp = self.experiment(key)
        rname = reward or self.env.reward_name
        if rname not in self.rewards:
            raise ConfigError(f"reward {rname!r} is not in {self.path.name}; known: {', '.join(self.rewards)}")
        spec = replace(
            self.env,
            reward_name=rname,
            reward=self.rewards[rname],
            perturbations=tuple(self.perturbations[p] for p in exp.perturbations),
            eval_horizon_s=exp.eval_horizon_s,
        )
        if profile is not None:
            prof = self.profile(profile)
            if prof.eval_horizon_s is not None:
                spec = replace(spec, eval_horizon_s=prof.eval_horizon_s)
            if prof.max_episode_steps is not None:
                spec = replace(spec, max_episode_steps=prof.max_episode_steps)
        if eval_horizon_s is not None:
            spec = replace(spec, eval_horizon_s=float(eval_horizon_s))
        return spec


def _natural(s: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s))


def default_matrix_path() -> Path:
    """``$CAPCTL_EXPERIMENTS``, else ``./experiments.toml``, else the repository's own."""
    env = os.environ.get("CAPCTL_EXPERIMENTS")
    if env:
        return Path(env)
    cwd = Path.cwd() / "experiments.toml"
    if cwd.exists():
        return cwd
    return REPO_ROOT / "experiments.toml"
