"""An experiment of the matrix as the gymnasium env: the entry point ``capctl/CapstoneAttitude-v0``
is registered with (``gymnasium.make(ENV_ID, experiment=5)``).

The simulator's :class:`~capctl.sim.env.CapstoneAttitudeEnv` takes a resolved
:class:`~capctl.sim.spec.SimSpec`; naming an experiment, a reward preset or perturbation presets
of ``experiments.toml`` is the matrix's business, so it is resolved here, on this side of the
one-way dependency (config -> sim).
"""

from __future__ import annotations

import os
from typing import Any

from capctl.config.load import make_env_spec
from capctl.errors import ConfigError
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.spec import SimSpec

__all__ = ["experiment_env"]


def experiment_env(experiment: int | str | None = None, *, spec: SimSpec | None = None,
                   experiments_file: str | os.PathLike[str] | None = None, reward: str | None = None,
                   perturbations: list[str] | None = None, render_mode: str | None = None,
                   width: int = 480, height: int = 480, **overrides: Any) -> CapstoneAttitudeEnv:
    """The env of an experiment of ``experiments.toml`` (default 1, reward / perturbation presets by
    name, keyword overrides of the spec's fields), or of an already resolved ``spec``."""
    if spec is None:
        spec = make_env_spec(1 if experiment is None else experiment, experiments_file=experiments_file,
                             reward=reward, perturbations=perturbations, **overrides)
        overrides = {}
    else:
        named = {k: v for k, v in {"experiment": experiment, "experiments_file": experiments_file,
                                   "reward": reward, "perturbations": perturbations}.items() if v is not None}
        if named:
            raise ConfigError(f"spec= is already resolved: pass {', '.join(named)} to make_env_spec instead, "
                              "or leave spec out")
    return CapstoneAttitudeEnv(spec, render_mode=render_mode, width=width, height=height, **overrides)


# what gymnasium.make reads off its entry point (render modes, before the env exists)
experiment_env.metadata = CapstoneAttitudeEnv.metadata  # type: ignore[attr-defined]
