"""``experiments.toml`` -> a :class:`~capctl.config.matrix.Matrix` of frozen, validated specs.

The file is parsed and validated once, a section at a time; unknown keys, wrong types, unknown
preset names and out-of-range values raise :class:`~capctl.errors.ConfigError` naming the file,
the key and, where it can be found, the line (:class:`~capctl.config.reader.Reader`). The
perturbation kinds and their parameters are the simulator's (:mod:`capctl.sim.registry`); the
env's numbers are validated again by :class:`~capctl.sim.spec.SimSpec` itself.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import Any

from capctl.config.matrix import Matrix, default_matrix_path
from capctl.config.reader import NONNEG as _NONNEG
from capctl.config.reader import POS as _POS
from capctl.config.reader import UNIT as _UNIT
from capctl.config.reader import Reader
from capctl.config.specs import MODEL_SELECTION, VALIDATION_RANKS, AlgoSpec, ExperimentSpec, ImitationSpec, ProfileSpec
from capctl.errors import ConfigError
from capctl.sim.observation import OBS_COMPONENTS
from capctl.sim.registry import PERTURBATIONS, PerturbationSpec
from capctl.sim.rewards import RewardWeights
from capctl.sim.spec import INITIAL_ATTITUDES, SimSpec

__all__ = ["load_matrix", "make_env_spec"]

#: the algorithm presets' numbers that have a narrower meaningful range than ">= 0"
_ALGO_FLOATS = {
    "gamma": (_UNIT, "a number in (0, 1] (the discount)"),
    "tau": (_UNIT, "a number in (0, 1] (the target networks' soft-update rate)"),
    "learning_rate_start": (_POS, "a number > 0"),
    "learning_rate_end": (_POS, "a number > 0"),
    "action_noise_sigma": (_NONNEG, "a number >= 0"),
}


def load_matrix(path: str | os.PathLike[str] | None = None) -> Matrix:
    """Parse and validate ``experiments.toml`` (default: :func:`default_matrix_path`)."""
    p = Path(path) if path is not None else default_matrix_path()
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"experiments file not found: {p}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {p}: {exc.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    r = Reader(p, text)
    r.unknown(raw, {"schema", "env", "rewards", "perturbations", "algorithms", "profiles", "experiment",
                    "imitation"}, "")
    schema = r.get(raw, "schema", int, "")
    if schema != 1:
        raise r.fail("schema", f"unsupported schema {schema}; this capctl reads schema 1")
    rewards = _rewards(r, raw)
    perts = _perturbations(r, raw)
    env = _env(r, raw, p, rewards)
    algos = _algorithms(r, raw)
    profiles = _profiles(r, raw)
    imitation = _imitation(r, raw)
    exps = _experiments(r, raw, perts)
    keys = {e.key for e in exps}
    for name, prof in profiles.items():
        for key, _steps in prof.experiment_timesteps:
            if key not in keys:
                raise r.fail(f"profiles.{name}.experiment_timesteps.{key}",
                             f"experiment {key!r} is not in the matrix; known: {', '.join(e.key for e in exps)}")
    used = set(range(env.eval_seed, env.eval_seed + env.eval_states + 1))  # the states' and their episodes' seeds
    for name, prof in profiles.items():
        validates = "best_validation" in (prof.model_selection, prof.learner_selection)
        n_val = prof.validation_states or env.eval_states
        if validates and used & set(range(prof.validation_seed, prof.validation_seed + n_val + 1)):
            raise r.fail(f"profiles.{name}.validation_seed", f"{prof.validation_seed} would reuse the evaluation "
                         f"seeds ({env.eval_seed}..{env.eval_seed + env.eval_states}): validation must not "
                         "see the evaluation states")
    return Matrix(path=p.resolve(), env=env, rewards=rewards, perturbations=perts, algorithms=algos,
                  profiles=profiles, experiments=tuple(exps), imitation=imitation)


def make_env_spec(experiment: int | str = 1, *, experiments_file: str | os.PathLike[str] | None = None,
                  reward: str | None = None, perturbations: list[str] | None = None,
                  **overrides: Any) -> SimSpec:
    """A :class:`SimSpec` for an experiment of ``experiments.toml``, with keyword overrides.

    ``perturbations`` replaces the experiment's presets by other preset names.
    """
    matrix = load_matrix(experiments_file)
    spec = matrix.env_spec(experiment, reward=reward)
    if perturbations is not None:
        unknown = [p for p in perturbations if p not in matrix.perturbations]
        if unknown:
            raise ConfigError(f"unknown perturbation preset(s) {', '.join(map(repr, unknown))}; "
                              f"known: {', '.join(matrix.perturbations)}")
        overrides["perturbations"] = tuple(matrix.perturbations[p] for p in perturbations)
    return spec.with_overrides(**overrides) if overrides else spec


def _rewards(r: Reader, raw: dict) -> dict[str, RewardWeights]:
    rewards: dict[str, RewardWeights] = {}
    rtab = r.table(r.get(raw, "rewards", dict, ""), "rewards")
    rfields = {f.name for f in fields(RewardWeights)}
    for name, tab in rtab.items():
        kp = f"rewards.{name}"
        tab = r.table(tab, kp)
        r.unknown(tab, rfields, kp)
        kw = {k: r.get(tab, k, float, kp, check=_NONNEG, expect="a number >= 0") for k in rfields if k in tab}
        rewards[name] = RewardWeights(**kw)
    if not rewards:
        raise r.fail("rewards", "at least one reward preset is required")
    return rewards


def _perturbations(r: Reader, raw: dict) -> dict[str, PerturbationSpec]:
    """The presets, each of a kind registered in :data:`capctl.sim.registry.PERTURBATIONS` and with its parameters."""
    perts: dict[str, PerturbationSpec] = {}
    for name, tab in r.table(r.get(raw, "perturbations", dict, "", default={}), "perturbations").items():
        kp = f"perturbations.{name}"
        tab = r.table(tab, kp)
        kind = r.get(tab, "kind", str, kp)
        if kind not in PERTURBATIONS:
            raise r.fail(f"{kp}.kind", f"unknown perturbation kind {kind!r}; known: {', '.join(PERTURBATIONS)}")
        schema_k = PERTURBATIONS[kind].params
        r.unknown(tab, {"kind", "description", *schema_k}, kp)
        params = []
        for key, (typ, required, check, expect, unrecorded) in schema_k.items():
            v = r.get(tab, key, typ, kp, default=... if required else None, check=check, expect=expect)
            # a parameter written out at its default is recorded only when set (registry.Param)
            if v is not None and not (unrecorded is not None and v == unrecorded):
                params.append((key, tuple(v) if isinstance(v, list) else (float(v) if typ == (int, float) else v)))
        perts[name] = PerturbationSpec(name=name, kind=kind, params=tuple(params))
        problem = perts[name].problem()
        if problem:
            raise r.fail(kp, problem)
    return perts


def _env(r: Reader, raw: dict, p: Path, rewards: Mapping[str, RewardWeights]) -> SimSpec:
    """The [env] defaults every experiment's spec starts from (the model path relative to the file)."""
    etab = r.table(r.get(raw, "env", dict, ""), "env")
    envkeys = {"model", "frame_skip", "max_torque_nm", "antenna_axis", "target_direction", "max_rate_deg_s",
               "max_episode_steps", "initial_rate_max_deg_s", "reward", "eval_seed", "eval_states",
               "observation", "rate_obs_scale_deg_s", "init_near_target_fraction", "init_near_target_max_deg",
               "initial_attitude"}
    r.unknown(etab, envkeys, "env")
    model = r.get(etab, "model", str, "env")
    model_path = (p.parent / model).resolve()
    if not model_path.exists():
        raise r.fail("env.model", f"model file not found: {model_path}")
    reward_name = r.get(etab, "reward", str, "env")
    if reward_name not in rewards:
        raise r.fail("env.reward", f"unknown reward preset {reward_name!r}; known: {', '.join(rewards)}")
    return SimSpec(
        model_path=model_path,
        frame_skip=r.get(etab, "frame_skip", int, "env", check=_POS, expect="an integer > 0"),
        max_torque_nm=r.get(etab, "max_torque_nm", float, "env", check=_POS, expect="a number > 0"),
        antenna_axis=r.vec3(etab, "antenna_axis", "env"),
        target_direction=r.vec3(etab, "target_direction", "env"),
        max_rate_deg_s=r.get(etab, "max_rate_deg_s", float, "env", check=_POS, expect="a number > 0"),
        max_episode_steps=r.get(etab, "max_episode_steps", int, "env", check=_POS, expect="an integer > 0"),
        initial_rate_max_deg_s=r.get(etab, "initial_rate_max_deg_s", float, "env", check=_NONNEG,
                                     expect="a number >= 0"),
        reward_name=reward_name,
        reward=rewards[reward_name],
        eval_seed=r.get(etab, "eval_seed", int, "env", check=_NONNEG, expect="an integer >= 0"),
        eval_states=r.get(etab, "eval_states", int, "env", check=_POS, expect="an integer > 0"),
        **_env_learning_fields(r, etab),
    )


def _algorithms(r: Reader, raw: dict) -> dict[str, AlgoSpec]:
    algos: dict[str, AlgoSpec] = {}
    afields = {f.name: f for f in fields(AlgoSpec) if f.name != "name"}
    for name, tab in r.table(r.get(raw, "algorithms", dict, "", default={}), "algorithms").items():
        kp = f"algorithms.{name}"
        tab = r.table(tab, kp)
        r.unknown(tab, set(afields), kp)
        kw: dict[str, Any] = {}
        for key, f in afields.items():
            if key not in tab:
                continue
            if key == "kind":
                kw[key] = r.get(tab, key, str, kp, check=lambda s: s in ("sac", "ddpg", "ppo"),
                                expect='"sac", "ddpg" or "ppo"')
            elif key == "net_arch":
                kw[key] = tuple(r.get(tab, key, list, kp, check=lambda v: bool(v) and all(
                    isinstance(a, int) and a > 0 for a in v), expect="a list of positive integers"))
            elif f.type in ("int",):
                kw[key] = r.get(tab, key, int, kp, check=_POS if key != "learning_starts" else _NONNEG,
                                expect="a positive integer")
            else:
                check, expect = _ALGO_FLOATS.get(key, (_NONNEG, "a number >= 0"))
                kw[key] = r.get(tab, key, float, kp, check=check, expect=expect)
        for req in ("kind", "learning_rate_start", "learning_rate_end", "batch_size"):
            if req not in kw:
                raise r.fail(kp, f"missing required key {req!r}")
        algos[name] = AlgoSpec(name=name, **kw)
    return algos


def _profiles(r: Reader, raw: dict) -> dict[str, ProfileSpec]:
    profiles: dict[str, ProfileSpec] = {}
    pfields = {f.name for f in fields(ProfileSpec)} - {"name"}
    for name, tab in r.table(r.get(raw, "profiles", dict, "", default={}), "profiles").items():
        kp = f"profiles.{name}"
        tab = r.table(tab, kp)
        r.unknown(tab, pfields, kp)
        kw: dict[str, Any] = {}
        if "description" in tab:
            kw["description"] = r.get(tab, "description", str, kp)
        for key in ("timesteps", "max_episode_steps", "learning_starts", "buffer_size", "checkpoint_every",
                    "rollout_episodes", "gen_train_timesteps", "demo_batch_size", "bc_epochs"):
            if key in tab:
                kw[key] = r.get(tab, key, int, kp, check=_POS if key != "learning_starts" else _NONNEG,
                                expect="a positive integer")
        for key in ("timesteps_scale", "eval_horizon_s", "validation_horizon_s"):
            if key in tab:
                kw[key] = r.get(tab, key, float, kp, check=_POS, expect="a number > 0")
        if "gamma" in tab:
            kw["gamma"] = r.get(tab, "gamma", float, kp, check=lambda g: math.isfinite(g) and 0 < g <= 1,
                                expect="a number in (0, 1]")
        if "model_selection" in tab:
            kw["model_selection"] = r.get(tab, "model_selection", str, kp, check=lambda v: v in MODEL_SELECTION,
                                          expect=" or ".join(repr(v) for v in MODEL_SELECTION))
        if "learner_selection" in tab:
            kw["learner_selection"] = r.get(tab, "learner_selection", str, kp, check=lambda v: v in MODEL_SELECTION,
                                            expect=" or ".join(repr(v) for v in MODEL_SELECTION))
        if "validation_seed" in tab:
            kw["validation_seed"] = r.get(tab, "validation_seed", int, kp, check=_NONNEG, expect="an integer >= 0")
        if "validation_states" in tab:
            kw["validation_states"] = r.get(tab, "validation_states", int, kp, check=_POS,
                                            expect="a positive integer (unset: the experiment's eval_states)")
        if "validation_rank" in tab:
            kw["validation_rank"] = r.get(tab, "validation_rank", str, kp, check=lambda v: v in VALIDATION_RANKS,
                                          expect=" or ".join(repr(v) for v in VALIDATION_RANKS))
        if "validation_every" in tab:
            kw["validation_every"] = r.get(tab, "validation_every", int, kp, check=_NONNEG,
                                           expect="an integer >= 0")
            if kw["validation_every"] and kw.get("model_selection", "final") == "final":
                raise r.fail(f"{kp}.validation_every", "validates for model_selection = \"best_validation\"; "
                             "this profile hands on its final model")
        if "experiment_timesteps" in tab:
            own = r.table(tab["experiment_timesteps"], f"{kp}.experiment_timesteps")
            kw["experiment_timesteps"] = tuple(
                (str(k), r.get(own, k, int, f"{kp}.experiment_timesteps", check=_POS, expect="a positive integer"))
                for k in own)
        profiles[name] = ProfileSpec(name=name, **kw)
    return profiles


def _imitation(r: Reader, raw: dict) -> ImitationSpec:
    itab = r.table(r.get(raw, "imitation", dict, "", default={}), "imitation")
    ifields = {f.name: f for f in fields(ImitationSpec)}
    r.unknown(itab, set(ifields), "imitation")
    ikw: dict[str, Any] = {}
    for key, f in ifields.items():
        if key not in itab:
            continue
        if f.type.startswith("tuple"):
            ikw[key] = tuple(r.get(itab, key, list, "imitation", check=lambda v: bool(v) and all(
                isinstance(a, int) and a > 0 for a in v), expect="a list of positive integers"))
        elif f.type == "int":
            ikw[key] = r.get(itab, key, int, "imitation", check=_POS, expect="an integer > 0")
        else:
            ikw[key] = r.get(itab, key, float, "imitation", check=_POS, expect="a number > 0")
    return ImitationSpec(**ikw)


def _experiments(r: Reader, raw: dict, perts: Mapping[str, PerturbationSpec]) -> list[ExperimentSpec]:
    """The [[experiment]] rows, a variant table expanded into one spec per variant."""
    exps: list[ExperimentSpec] = []
    seen: set[str] = set()
    elist = r.get(raw, "experiment", list, "")
    for i, tab in enumerate(elist):
        kp = f"experiment[{i}]"
        tab = r.table(tab, kp)
        r.unknown(tab, {"id", "description", "perturbations", "timesteps", "eval_horizon_s", "variants",
                        "default_variant"}, kp)
        eid = r.get(tab, "id", int, kp, check=_POS, expect="an integer > 0")
        desc = r.get(tab, "description", str, kp)
        base_perts = _pert_list(r, tab, "perturbations", kp, perts)
        steps = r.get(tab, "timesteps", int, kp, check=_POS, expect="an integer > 0")
        horizon = r.get(tab, "eval_horizon_s", float, kp, check=_POS, expect="a number > 0")
        variants = r.table(r.get(tab, "variants", dict, kp, default={}), f"{kp}.variants")
        default_variant = r.get(tab, "default_variant", str, kp, default="")
        if variants and default_variant not in variants:
            raise r.fail(f"{kp}.default_variant", f"must name one of the variants: {', '.join(variants)}")
        entries = [(default_variant or "default", base_perts, True)] if not variants else [
            (vn, tuple(base_perts) + _pert_list(r, {"v": vv}, "v", f"{kp}.variants.{vn}", perts),
             vn == default_variant) for vn, vv in variants.items()]
        for vname, plist, is_default in entries:
            e = ExperimentSpec(id=eid, variant=vname, description=desc, perturbations=tuple(plist),
                               timesteps=steps, eval_horizon_s=horizon, is_default_variant=is_default)
            if e.key in seen:
                raise r.fail(f"{kp}.id", f"duplicate experiment {e.key}")
            seen.add(e.key)
            exps.append(e)
    return exps


def _env_learning_fields(r: Reader, etab: dict) -> dict[str, Any]:
    """The optional [env] fields that shape what SAC learns from (docs/learning.md)."""
    d = SimSpec()
    obs = r.get(etab, "observation", list, "env", default=list(d.observation),
                check=lambda v: bool(v) and all(c in OBS_COMPONENTS for c in v) and len(set(v)) == len(v),
                expect=f"a non-empty list of distinct names from {', '.join(OBS_COMPONENTS)}")
    return {
        "observation": tuple(obs),
        "rate_obs_scale_deg_s": r.get(etab, "rate_obs_scale_deg_s", float, "env", default=d.rate_obs_scale_deg_s,
                                      check=_POS, expect="a number > 0"),
        "init_near_target_fraction": r.get(etab, "init_near_target_fraction", float, "env",
                                           default=d.init_near_target_fraction,
                                           check=lambda v: 0.0 <= v <= 1.0, expect="a number in [0, 1]"),
        "init_near_target_max_deg": r.get(etab, "init_near_target_max_deg", float, "env",
                                          default=d.init_near_target_max_deg,
                                          check=lambda v: 0.0 < v <= 180.0, expect="a number in (0, 180]"),
        "initial_attitude": r.get(etab, "initial_attitude", str, "env", default=d.initial_attitude,
                                  check=lambda v: v in INITIAL_ATTITUDES,
                                  expect=" or ".join(f'"{a}"' for a in INITIAL_ATTITUDES)),
    }


def _pert_list(r: Reader, tab: dict, key: str, kp: str, perts: Mapping[str, PerturbationSpec]) -> tuple[str, ...]:
    v = r.get(tab, key, list, kp, check=lambda x: all(isinstance(a, str) for a in x), expect="a list of preset names")
    for name in v:
        if name not in perts:
            raise r.fail(f"{kp}.{key}" if key != "v" else kp,
                         f"unknown perturbation preset {name!r}; known: {', '.join(perts)}")
    return tuple(v)
