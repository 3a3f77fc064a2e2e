"""``experiments.toml`` -> frozen, validated objects.

The file is parsed and validated once; unknown keys, wrong types, unknown preset names and
out-of-range values raise :class:`~capctl.errors.ConfigError` naming the file, the key and,
where it can be found, the line. Nothing downstream reads the TOML again.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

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
from capctl.sim.rewards import RewardWeights

__all__ = [
    "PerturbationSpec",
    "EnvSpec",
    "AlgoSpec",
    "ProfileSpec",
    "ImitationSpec",
    "ExperimentSpec",
    "Matrix",
    "load_matrix",
    "default_matrix_path",
    "env_spec_to_dict",
    "env_spec_from_dict",
    "recorded_env_problem",
    "PERTURBATION_KINDS",
]

REPO_ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- perturbations
@dataclass(frozen=True)
class PerturbationSpec:
    """A named perturbation preset: its ``kind`` and parameters (TOML units)."""

    name: str
    kind: str
    params: tuple[tuple[str, Any], ...] = ()

    def problem(self) -> str | None:
        """Why this preset (typically one a run recorded) must not be simulated, or None.

        A misalignment recorded without its ``frame`` is the inertial-frame product of capctl
        before issue 17 (``q' = dq (x) q`` in Hamilton form): under the 6-float observation the
        true error is not a function of what the agent sees, so such runs are invalid; they are
        never rebuilt, resumed or reported (``docs/model.md``).
        """
        if self.kind == "misalignment" and dict(self.params).get("frame") is None:
            return (f"perturbation {self.name!r} is a misalignment recorded without its frame: the "
                    "inertial-frame product of capctl before the body-frame fix (issue 17), whose true error "
                    "the agent cannot observe; runs recorded with it are invalid: train them again")
        return None

    def build(self, agent_dt: float) -> Perturbation:
        """The runtime perturbation object (a fresh one: they hold per-episode state)."""
        p = dict(self.params)
        if self.kind == "gyro_noise":
            return GyroNoise(sigma_deg_s=p["sigma_deg_s"], name=self.name)
        if self.kind == "gyro_bias":
            return GyroBias(sigma_deg_s=p["sigma_deg_s"], name=self.name)
        if self.kind == "gyro_drift":
            return GyroDrift(sigma=p["sigma_deg_s_sqrt_s"], dt=agent_dt, name=self.name)
        if self.kind == "torque_failure":
            axes = tuple(AXES[a] for a in p["axes"])
            return TorqueFailure(axes=axes, gamma=p.get("gamma", 0.0), mode=p["mode"], name=self.name)
        if self.kind == "misalignment":
            problem = self.problem()
            if problem:
                raise ConfigError(problem)
            return Misalignment(euler_321_deg=tuple(p["euler_321_deg"]), frame=p["frame"], name=self.name)
        raise ConfigError(f"unknown perturbation kind {self.kind!r}")  # unreachable after validation


def _nonneg(v: float) -> bool:
    return v >= 0


# kind -> {param: (type, required, check, description)}
PERTURBATION_KINDS: dict[str, dict[str, tuple[type | tuple[type, ...], bool, Any, str]]] = {
    "gyro_noise": {"sigma_deg_s": ((int, float), True, _nonneg, "a number >= 0")},
    "gyro_bias": {"sigma_deg_s": ((int, float), True, _nonneg, "a number >= 0")},
    "gyro_drift": {"sigma_deg_s_sqrt_s": ((int, float), True, _nonneg, "a number >= 0")},
    "torque_failure": {
        "axes": (str, True, lambda s: bool(s) and set(s) <= set("xyz") and len(set(s)) == len(s),
                 'axis letters such as "x", "yz" or "xyz"'),
        "mode": (str, True, lambda s: s in ("scaled", "dead"), '"scaled" or "dead"'),
        "gamma": ((int, float), False, lambda g: 0 <= g <= 1, "a number in [0, 1]"),
    },
    "misalignment": {
        "euler_321_deg": (list, True,
                          lambda v: len(v) == 3 and all(isinstance(a, (int, float)) for a in v),
                          "three numbers [phi, theta, psi] in degrees"),
        # required, so no run records a misalignment without saying which product it used; only the
        # body frame is observable (the inertial one is the pre-fix bug: docs/model.md)
        "frame": (str, True, lambda s: s == "body",
                  '"body" (the sensor rotated in the body: q\' = q (x) dq in Hamilton form, docs/model.md)'),
    },
}


# --------------------------------------------------------------------------- env
@dataclass(frozen=True)
class EnvSpec:
    """Everything the environment needs, resolved (paths absolute, presets expanded)."""

    model_path: Path = REPO_ROOT / "models" / "capstone.xml"
    frame_skip: int = 10
    max_torque_nm: float = 0.1
    antenna_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    target_direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    max_rate_deg_s: float = 10.0
    max_episode_steps: int = 1000
    initial_rate_max_deg_s: float = 0.5
    #: observation components, in order (names of :data:`capctl.sim.task.OBS_COMPONENTS`)
    observation: tuple[str, ...] = ("q_perceived", "rate_measured", "target_body")
    #: the measured rate enters the observation divided by this (deg/s)
    rate_obs_scale_deg_s: float = 10.0
    #: training episodes only: this fraction starts with the antenna within ``init_near_target_max_deg``
    init_near_target_fraction: float = 0.0
    init_near_target_max_deg: float = 30.0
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
        from capctl.sim.observation import OBS_COMPONENTS  # numpy only; no cycle at import time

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

    def with_overrides(self, **kw: Any) -> EnvSpec:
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
        return replace(self, **kw)


# --------------------------------------------------------------------------- algorithms
@dataclass(frozen=True)
class AlgoSpec:
    """An RL algorithm preset (SB3 hyperparameters, paper Appendix A for SAC)."""

    name: str
    kind: str  # "sac" | "ddpg" | "ppo"
    learning_rate_start: float
    learning_rate_end: float
    batch_size: int
    buffer_size: int = 1_000_000
    learning_starts: int = 1000
    train_freq: int = 1
    gradient_steps: int = 1
    gamma: float = 0.99
    tau: float = 0.005
    net_arch: tuple[int, ...] = (256, 256)
    action_noise_sigma: float = 0.1  # DDPG exploration (Gaussian, fraction of the action range)
    n_steps: int = 2048  # PPO rollout length
    n_epochs: int = 10  # PPO epochs


# --------------------------------------------------------------------------- imitation
@dataclass(frozen=True)
class ImitationSpec:
    """GAIL and BC settings (imitation 1.0.1); the learner's RL hyperparameters are the expert's."""

    rollout_episodes: int = 20
    demo_batch_size: int = 256
    gen_train_timesteps: int = 2000
    gen_replay_buffer_capacity: int = 10000
    n_disc_updates_per_round: int = 4
    disc_learning_rate: float = 3e-4
    reward_net_hidden: tuple[int, ...] = (32, 32)
    bc_batch_size: int = 64
    bc_epochs: int = 20
    bc_learning_rate: float = 1e-3
    bc_net_arch: tuple[int, ...] = (256, 256)
    ablation_expert_buffer: int = 2000


# --------------------------------------------------------------------------- profiles
@dataclass(frozen=True)
class ProfileSpec:
    """Budget scaling without editing the matrix.

    ``timesteps`` replaces every experiment's budget; else ``timesteps_scale`` multiplies it.
    ``eval_horizon_s`` / ``max_episode_steps`` override the experiment's where set.

    ``model_selection`` decides which weights an expert run hands on as its model: ``"final"``
    (the last update's) or ``"best_validation"``: the checkpoint (or final model) whose
    deterministic policy scores best from ``eval_states`` *validation* initial states, drawn from
    ``validation_seed`` (never the evaluation states), over ``validation_horizon_s``
    (highest duty cycle, then lowest RMS error). See ``docs/choices.md``.
    ``validation_every`` (steps; 0: at the checkpoints only) also scores the policy between
    checkpoints and keeps the weights of a step only while it is the best so far, as SB3's
    ``EvalCallback`` keeps its best model.
    """

    name: str
    description: str = ""
    timesteps: int | None = None
    timesteps_scale: float = 1.0
    eval_horizon_s: float | None = None
    max_episode_steps: int | None = None
    learning_starts: int | None = None
    buffer_size: int | None = None
    checkpoint_every: int = 100_000
    rollout_episodes: int | None = None
    gen_train_timesteps: int | None = None
    demo_batch_size: int | None = None
    bc_epochs: int | None = None
    model_selection: str = "final"
    validation_seed: int = 7_000_001
    validation_horizon_s: float = 300.0
    validation_every: int = 0
    #: the discount of every algorithm preset under this profile (None: the preset's own, SB3's default)
    gamma: float | None = None

    def budget(self, paper_timesteps: int) -> int:
        if self.timesteps is not None:
            return self.timesteps
        return max(1, int(round(paper_timesteps * self.timesteps_scale)))


# --------------------------------------------------------------------------- experiments
@dataclass(frozen=True)
class ExperimentSpec:
    """One row of the paper's Table 1 (or a variant of it, ``key = "11:1e-2"``)."""

    id: int
    variant: str
    description: str
    perturbations: tuple[str, ...]
    timesteps: int
    eval_horizon_s: float
    is_default_variant: bool = True

    @property
    def key(self) -> str:
        return str(self.id) if self.is_default_variant else f"{self.id}:{self.variant}"

    @property
    def label(self) -> str:
        return f"exp{self.id:02d}" + ("" if self.is_default_variant else f"-{self.variant}")


@dataclass(frozen=True)
class Matrix:
    """The parsed ``experiments.toml``."""

    path: Path
    env: EnvSpec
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

    def profile(self, name: str) -> ProfileSpec:
        if name not in self.profiles:
            raise ConfigError(f"profile {name!r} is not in {self.path.name}; known: {', '.join(self.profiles)}")
        return self.profiles[name]

    def algorithm(self, name: str) -> AlgoSpec:
        if name not in self.algorithms:
            raise ConfigError(f"algorithm {name!r} is not in {self.path.name}; known: {', '.join(self.algorithms)}")
        return self.algorithms[name]

    def env_spec(self, key: str | int, *, reward: str | None = None, profile: str | None = None,
                 eval_horizon_s: float | None = None) -> EnvSpec:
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


def env_spec_to_dict(spec: EnvSpec) -> dict[str, Any]:
    """A JSON-able record of a resolved env (the model as file name + sha256, not a local path)."""
    import hashlib

    d = asdict(spec)
    d["model_path"] = {"file": spec.model_path.name,
                       "sha256": hashlib.sha256(spec.model_path.read_bytes()).hexdigest()}
    d["antenna_axis"] = list(spec.antenna_axis)
    d["target_direction"] = list(spec.target_direction)
    d["observation"] = list(spec.observation)
    d["perturbations"] = [{"name": p.name, "kind": p.kind, "params": {k: (list(v) if isinstance(v, tuple) else v)
                                                                       for k, v in p.params}}
                          for p in spec.perturbations]
    return d


def _recorded_perturbations(records) -> tuple[PerturbationSpec, ...]:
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


def env_spec_from_dict(d: Mapping[str, Any], model_dir: Path | None = None) -> EnvSpec:
    """Rebuild the :class:`EnvSpec` a run recorded (the model file must still match its sha256;
    an env with a :func:`recorded_env_problem` is refused)."""
    import hashlib

    problem = recorded_env_problem(d)
    if problem:
        raise ConfigError(problem)
    d = dict(d)
    mp = d.pop("model_path")
    path = (model_dir or REPO_ROOT / "models") / mp["file"]
    if not path.exists() or hashlib.sha256(path.read_bytes()).hexdigest() != mp["sha256"]:
        raise ConfigError(f"the model file {path} is missing or differs from the one this run used "
                          f"(sha256 {mp['sha256'][:12]}...)")
    perts = _recorded_perturbations(d.pop("perturbations"))
    reward = RewardWeights(**d.pop("reward"))
    if "observation" in d:  # runs recorded before the field existed used the default
        d["observation"] = tuple(d["observation"])
    return EnvSpec(model_path=path, perturbations=perts, reward=reward,
                   antenna_axis=tuple(d.pop("antenna_axis")), target_direction=tuple(d.pop("target_direction")), **d)


def _env_learning_fields(r, etab: dict) -> dict[str, Any]:
    """The optional [env] fields that shape what SAC learns from (docs/learning.md)."""
    from capctl.sim.observation import OBS_COMPONENTS

    d = EnvSpec()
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
    }


def _natural(s: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s))


# --------------------------------------------------------------------------- parsing
def default_matrix_path() -> Path:
    """``$CAPCTL_EXPERIMENTS``, else ``./experiments.toml``, else the repository's own."""
    env = os.environ.get("CAPCTL_EXPERIMENTS")
    if env:
        return Path(env)
    cwd = Path.cwd() / "experiments.toml"
    if cwd.exists():
        return cwd
    return REPO_ROOT / "experiments.toml"


class _Reader:
    """Type-checked access to a TOML table, with error messages that name file, key and line."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = text.splitlines()

    def line_of(self, keypath: str) -> int | None:
        """Best-effort line number of a dotted key (``experiment[3].timesteps``)."""
        parts = keypath.split(".")
        start = 0
        header = None
        # find the table header: the longest prefix that appears as [a.b] or [[a]]
        m = re.match(r"(\w+)\[(\d+)\]", parts[0])
        if m:
            name, idx = m.group(1), int(m.group(2))
            count = -1
            for i, line in enumerate(self.lines):
                if line.strip() == f"[[{name}]]":
                    count += 1
                    if count == idx:
                        start, header = i, name
                        break
            rest = parts[1:]
        else:
            for k in range(len(parts), 0, -1):
                h = "[" + ".".join(parts[:k]) + "]"
                for i, line in enumerate(self.lines):
                    if line.strip().startswith(h):
                        start, header = i, h
                        break
                if header:
                    rest = parts[k:]
                    break
            else:
                rest = parts
        if not rest:
            return start + 1 if header else None
        key = rest[-1]
        for i in range(start + (1 if header else 0), len(self.lines)):
            s = self.lines[i].strip()
            if header and i > start and s.startswith("["):
                break
            if re.match(rf"{re.escape(key)}\s*=", s):
                return i + 1
        return start + 1 if header else None

    def fail(self, keypath: str, msg: str) -> ConfigError:
        line = self.line_of(keypath) if keypath else None
        where = f"{self.path}" + (f":{line}" if line else "")
        return ConfigError(f"{where}: {keypath + ': ' if keypath else ''}{msg}")

    def table(self, obj: Any, keypath: str) -> dict:
        if not isinstance(obj, dict):
            raise self.fail(keypath, f"expected a table, got {type(obj).__name__}")
        return obj

    def unknown(self, obj: dict, allowed: set[str], keypath: str) -> None:
        bad = sorted(set(obj) - allowed)
        if bad:
            sub = f"{keypath}.{bad[0]}" if keypath else bad[0]
            raise self.fail(sub, f"unknown key {bad[0]!r}; allowed: {', '.join(sorted(allowed))}")

    def get(self, obj: dict, key: str, typ: Any, keypath: str, default: Any = ..., check=None,
            expect: str = "") -> Any:
        kp = f"{keypath}.{key}" if keypath else key
        if key not in obj:
            if default is ...:
                raise self.fail(keypath or key, f"missing required key {key!r}")
            return default
        v = obj[key]
        ok = isinstance(v, typ) and not (isinstance(v, bool) and typ in (int, float, (int, float)))
        if typ is float and isinstance(v, int) and not isinstance(v, bool):
            v, ok = float(v), True
        if not ok:
            raise self.fail(kp, f"expected {expect or _tname(typ)}, got {v!r}")
        if _has_nonfinite(v):  # TOML reads inf and nan: no setting of capctl's means either
            raise self.fail(kp, f"expected {expect or 'a finite number'}, got {v!r} (inf and nan are not allowed)")
        if check is not None and not check(v):
            raise self.fail(kp, f"expected {expect}, got {v!r}")
        return v

    def vec3(self, obj: dict, key: str, keypath: str, default: Any = ...) -> tuple[float, float, float]:
        v = self.get(obj, key, list, keypath, default=default,
                     check=lambda x: len(x) == 3 and all(
                         isinstance(a, (int, float)) and not isinstance(a, bool) for a in x),
                     expect="three numbers")
        t = tuple(float(a) for a in v)
        if math.sqrt(sum(a * a for a in t)) < 1e-9:
            raise self.fail(f"{keypath}.{key}", "must not be the zero vector")
        return t  # type: ignore[return-value]


def _has_nonfinite(v: Any) -> bool:
    if isinstance(v, float):
        return not math.isfinite(v)
    if isinstance(v, list):
        return any(_has_nonfinite(a) for a in v)
    return False


def _tname(t: Any) -> str:
    if isinstance(t, tuple):
        return " or ".join(x.__name__ for x in t)
    return {"int": "an integer", "float": "a number", "str": "a string", "list": "a list",
            "bool": "true or false", "dict": "a table"}.get(t.__name__, t.__name__)


MODEL_SELECTION = ("final", "best_validation")
_POS = lambda v: v > 0  # noqa: E731
_NONNEG = lambda v: v >= 0  # noqa: E731
_UNIT = lambda v: 0 < v <= 1  # noqa: E731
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
    r = _Reader(p, text)
    r.unknown(raw, {"schema", "env", "rewards", "perturbations", "algorithms", "profiles", "experiment",
                    "imitation"}, "")
    schema = r.get(raw, "schema", int, "")
    if schema != 1:
        raise r.fail("schema", f"unsupported schema {schema}; this capctl reads schema 1")

    # rewards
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

    # perturbations
    perts: dict[str, PerturbationSpec] = {}
    for name, tab in r.table(r.get(raw, "perturbations", dict, "", default={}), "perturbations").items():
        kp = f"perturbations.{name}"
        tab = r.table(tab, kp)
        kind = r.get(tab, "kind", str, kp)
        if kind not in PERTURBATION_KINDS:
            raise r.fail(f"{kp}.kind", f"unknown perturbation kind {kind!r}; known: {', '.join(PERTURBATION_KINDS)}")
        schema_k = PERTURBATION_KINDS[kind]
        r.unknown(tab, {"kind", "description", *schema_k}, kp)
        params = []
        for key, (typ, required, check, expect) in schema_k.items():
            v = r.get(tab, key, typ, kp, default=... if required else None, check=check, expect=expect)
            if v is not None:
                params.append((key, tuple(v) if isinstance(v, list) else (float(v) if typ == (int, float) else v)))
        perts[name] = PerturbationSpec(name=name, kind=kind, params=tuple(params))

    # env defaults
    etab = r.table(r.get(raw, "env", dict, ""), "env")
    envkeys = {"model", "frame_skip", "max_torque_nm", "antenna_axis", "target_direction", "max_rate_deg_s",
               "max_episode_steps", "initial_rate_max_deg_s", "reward", "eval_seed", "eval_states",
               "observation", "rate_obs_scale_deg_s", "init_near_target_fraction", "init_near_target_max_deg"}
    r.unknown(etab, envkeys, "env")
    model = r.get(etab, "model", str, "env")
    model_path = (p.parent / model).resolve()
    if not model_path.exists():
        raise r.fail("env.model", f"model file not found: {model_path}")
    reward_name = r.get(etab, "reward", str, "env")
    if reward_name not in rewards:
        raise r.fail("env.reward", f"unknown reward preset {reward_name!r}; known: {', '.join(rewards)}")
    env = EnvSpec(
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

    # algorithms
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

    # profiles
    profiles: dict[str, ProfileSpec] = {}
    pfields = {f.name for f in fields(ProfileSpec)} - {"name"}
    for name, tab in r.table(r.get(raw, "profiles", dict, "", default={}), "profiles").items():
        kp = f"profiles.{name}"
        tab = r.table(tab, kp)
        r.unknown(tab, pfields, kp)
        kw = {}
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
        if "validation_seed" in tab:
            kw["validation_seed"] = r.get(tab, "validation_seed", int, kp, check=_NONNEG, expect="an integer >= 0")
        if "validation_every" in tab:
            kw["validation_every"] = r.get(tab, "validation_every", int, kp, check=_NONNEG,
                                           expect="an integer >= 0")
            if kw["validation_every"] and kw.get("model_selection", "final") == "final":
                raise r.fail(f"{kp}.validation_every", "validates for model_selection = \"best_validation\"; "
                             "this profile hands on its final model")
        profiles[name] = ProfileSpec(name=name, **kw)

    # imitation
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
    imitation = ImitationSpec(**ikw)

    # experiments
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
    used = set(range(env.eval_seed, env.eval_seed + env.eval_states + 1))  # the states' and their episodes' seeds
    for name, prof in profiles.items():
        if prof.model_selection != "final" and used & set(range(prof.validation_seed,
                                                                prof.validation_seed + env.eval_states + 1)):
            raise r.fail(f"profiles.{name}.validation_seed", f"{prof.validation_seed} would reuse the evaluation "
                         f"seeds ({env.eval_seed}..{env.eval_seed + env.eval_states}): validation must not "
                         "see the evaluation states")
    return Matrix(path=p.resolve(), env=env, rewards=rewards, perturbations=perts, algorithms=algos,
                  profiles=profiles, experiments=tuple(exps), imitation=imitation)


def _pert_list(r: _Reader, tab: dict, key: str, kp: str, perts: Mapping[str, PerturbationSpec]) -> tuple[str, ...]:
    v = r.get(tab, key, list, kp, check=lambda x: all(isinstance(a, str) for a in x), expect="a list of preset names")
    for name in v:
        if name not in perts:
            raise r.fail(f"{kp}.{key}" if key != "v" else kp,
                         f"unknown perturbation preset {name!r}; known: {', '.join(perts)}")
    return tuple(v)
