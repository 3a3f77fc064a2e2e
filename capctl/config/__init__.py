"""``experiments.toml`` -> frozen, validated objects: the matrix reader.

The file is parsed and validated once; unknown keys, wrong types, unknown preset names and
out-of-range values raise :class:`~capctl.errors.ConfigError` naming the file, the key and,
where it can be found, the line. Nothing downstream reads the TOML again.

The reader depends on the simulator, never the reverse: the simulator's spec
(:class:`~capctl.sim.spec.SimSpec`) and the perturbation kinds (:mod:`capctl.sim.registry`)
live in :mod:`capctl.sim` and know nothing of TOML.

* :mod:`~capctl.config.load` the TOML reader (a section at a time) and :func:`make_env_spec`;
* :mod:`~capctl.config.reader` type-checked reads with file:line errors;
* :mod:`~capctl.config.matrix` the parsed :class:`Matrix`, an experiment's env spec;
* :mod:`~capctl.config.specs` algorithm presets, imitation settings, profiles, experiments;
* :mod:`~capctl.config.env` the registered gymnasium entry point (an experiment as the env; it
  imports MuJoCo, so it is not imported here).

``capctl.config.X`` re-exports every public name of these but the entry point.
"""

from __future__ import annotations

from capctl.config.load import load_matrix, make_env_spec
from capctl.config.matrix import REPO_ROOT, Matrix, default_matrix_path
from capctl.config.specs import (
    MODEL_SELECTION,
    VALIDATION_RANKS,
    AlgoSpec,
    ExperimentSpec,
    ImitationSpec,
    ProfileSpec,
    gail_round_steps,
)
from capctl.errors import ConfigError
from capctl.sim.registry import PERTURBATIONS, PerturbationSpec
from capctl.sim.spec import SimSpec, env_spec_from_dict, env_spec_to_dict, recorded_env_problem

__all__ = [
    "PerturbationSpec",
    "SimSpec",
    "AlgoSpec",
    "ProfileSpec",
    "ImitationSpec",
    "ExperimentSpec",
    "gail_round_steps",
    "Matrix",
    "load_matrix",
    "make_env_spec",
    "default_matrix_path",
    "env_spec_to_dict",
    "env_spec_from_dict",
    "recorded_env_problem",
    "PERTURBATION_KINDS",
    "MODEL_SELECTION",
    "VALIDATION_RANKS",
    "REPO_ROOT",
    "ConfigError",
]

#: kind -> {param: (type, required, check, description)}: the registry's parameters, as the reader uses them
PERTURBATION_KINDS = {name: kind.params for name, kind in PERTURBATIONS.items()}
