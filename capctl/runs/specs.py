"""A run's identity as typed values: the expert, evaluation, rollout and learner specs.

Each spec is a frozen dataclass whose :meth:`to_record` is exactly the config dict the run records
(and whose sha256 is the run's identity, ``capctl.store.repo.config_hash``), key for key, and whose
:meth:`from_record` reads back every config recorded by today's and earlier capctl. The rules of
the form "recorded only when set, so runs recorded before keep their identity" live here, once per
spec: a field absent from an old record takes the default that leaves it out again, so
``to_record(from_record(cfg)) == cfg`` for every record accepted.

A record with a key its spec does not know is refused (:class:`RecordError`): the key would be
dropped on the way back and the run's identity would move silently; a newer capctl's run is read
by that capctl. The env is kept as recorded (:class:`EnvRecord`): its record is the matrix
reader's format (``capctl.config.env_spec_to_dict``), the model as file name + sha256, which only
a machine with that model file can turn back into a simulator spec (:meth:`EnvRecord.spec`).

Pure values: no database, no torch.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from capctl.config import VALIDATION_RANKS, AlgoSpec, ImitationSpec, env_spec_from_dict, recorded_env_problem
from capctl.errors import CapctlError

__all__ = ["RecordError", "EnvRecord", "Selection", "ExpertSpec", "EvaluationSpec", "RolloutSpec", "LearnerSpec",
           "RunSpec", "SPECS", "spec_of", "algo_record", "imitation_record", "ADAM_OF_LEARNER_TRAINER"]


class RecordError(CapctlError):
    """A recorded run config that does not read as its kind's spec (unknown or missing keys)."""


def _check_keys(what: str, d: Mapping[str, Any], required: set[str], optional: set[str]) -> None:
    if not isinstance(d, Mapping):
        raise RecordError(f"{what} must be a mapping, got {type(d).__name__}")
    unknown = sorted(set(d) - required - optional)
    if unknown:
        raise RecordError(f"{what} has key(s) this capctl does not know: {', '.join(unknown)} (known: "
                          f"{', '.join(sorted(required | optional))}); reading it would move the run's identity")
    lacking = sorted(required - set(d))
    if lacking:
        raise RecordError(f"{what} lacks key(s) {', '.join(lacking)}")


def _tuples(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def _lists(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _nested(cls: type, what: str, d: Mapping[str, Any], prefix: str) -> tuple[Any, frozenset[str]]:
    """(``cls`` read from its record ``d``, the dotted names of the fields ``d`` left out).

    A field with a default may be absent (a record made before the field existed): it takes the
    default and is named in the second value, so that writing the record back leaves it out again."""
    names = {f.name for f in fields(cls)}
    required = {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}
    _check_keys(what, d, required, names - required)
    return cls(**{k: _tuples(v) for k, v in d.items()}), frozenset(f"{prefix}.{k}" for k in names - set(d))


def _nested_record(obj: Any, prefix: str, unrecorded: frozenset[str]) -> dict[str, Any]:
    return {k: _lists(v) for k, v in asdict(obj).items() if f"{prefix}.{k}" not in unrecorded}


def algo_record(a: AlgoSpec) -> dict[str, Any]:
    """The record of an algorithm preset (``net_arch`` as a JSON list)."""
    return _nested_record(a, "algo", frozenset())


def imitation_record(im: ImitationSpec) -> dict[str, Any]:
    """The record of a learner's imitation settings (tuples as JSON lists)."""
    return _nested_record(im, "imitation", frozenset())


@dataclass(frozen=True)
class EnvRecord:
    """The env a run recorded, kept exactly as recorded (its JSON), with typed accessors."""

    text: str  # the record as JSON, in its own key order

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> EnvRecord:
        if not isinstance(d, Mapping):
            raise RecordError(f"a run's env must be a mapping, got {type(d).__name__}")
        return cls(json.dumps(d))

    def to_record(self) -> dict[str, Any]:
        return json.loads(self.text)

    def _get(self, key: str) -> Any:
        return json.loads(self.text).get(key)

    @property
    def reward_name(self) -> str | None:
        return self._get("reward_name")

    @property
    def eval_horizon_s(self) -> float | None:
        """The horizon T of the run's env (None where the record has none)."""
        h = self._get("eval_horizon_s")
        return None if h is None else float(h)

    @property
    def perturbations(self) -> tuple[str, ...]:
        return tuple(p["name"] for p in (self._get("perturbations") or ()))

    def problem(self) -> str | None:
        """Why this env must never be rebuilt or reported (``capctl.config.recorded_env_problem``), or None."""
        return recorded_env_problem(self.to_record())

    def spec(self, model_dir: Path | None = None):
        """The simulator's spec of this env (the model file must still match the recorded sha256)."""
        return env_spec_from_dict(self.to_record(), model_dir)


@dataclass(frozen=True)
class Selection:
    """An expert's or a GAIL learner's model selection: which weights it hands on (``docs/choices.md``)."""

    rule: str
    seed: int
    horizon_s: float
    every: int = 0  # recorded only when set, so runs validated at checkpoints only keep their identity
    #: how many validation states (0: the experiment's ``eval_states``, as every run before this field);
    #: recorded only when set, so every run validated on ``eval_states`` keeps its identity
    states: int = 0
    #: the metric ranking the weights first (``capctl.config.VALIDATION_RANKS``); recorded only when
    #: not ``"duty_cycle"``, so every run ranked by duty cycle keeps its identity
    rank: str = "duty_cycle"

    def to_record(self) -> dict[str, Any]:
        d = {"rule": self.rule, "seed": self.seed, "horizon_s": self.horizon_s}
        if self.every:
            d["every"] = self.every
        if self.states:
            d["states"] = self.states
        if self.rank != "duty_cycle":
            d["rank"] = self.rank
        return d

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> Selection:
        _check_keys("a run's selection", d, {"rule", "seed", "horizon_s"}, {"every", "states", "rank"})
        if d.get("rank", cls.rank) not in VALIDATION_RANKS:
            raise RecordError(f"a run's selection ranks by {d['rank']!r}; this capctl knows "
                              f"{', '.join(VALIDATION_RANKS)}")
        return cls(**d)


class _Spec:
    KIND: ClassVar[str]
    #: top-level keys every record of this kind has, and those recorded only when set
    REQUIRED: ClassVar[frozenset[str]]
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def _read(cls, d: Mapping[str, Any]) -> dict[str, Any]:
        _check_keys(f"a recorded {cls.KIND} config", d, set(cls.REQUIRED) | {"kind"}, set(cls.OPTIONAL))
        if d["kind"] != cls.KIND:
            raise RecordError(f"a config of kind {d['kind']!r} is no {cls.KIND} run's")
        out = {k: v for k, v in d.items() if k != "kind"}
        out["env"] = EnvRecord.from_record(d["env"])
        return out


@dataclass(frozen=True)
class ExpertSpec(_Spec):
    """An expert run (SAC or DDPG): everything that decides its result."""

    experiment: str
    algo: AlgoSpec  # the preset with the profile's overrides
    reward: str
    env: EnvRecord
    total_timesteps: int
    seed: int
    profile: str
    checkpoint_every: int
    selection: Selection | None = None  # recorded only when set, so runs of the final model keep their identity
    trainer: str = "sb3"  # recorded only when not SB3's own, so SB3 runs keep their identity
    unrecorded: frozenset[str] = field(default=frozenset(), repr=False)  # algo fields an old record lacks

    KIND: ClassVar[str] = "expert"
    REQUIRED: ClassVar[frozenset[str]] = frozenset({"experiment", "algo", "reward", "env", "total_timesteps", "seed",
                                                    "profile", "checkpoint_every"})
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"selection", "trainer"})

    def to_record(self) -> dict[str, Any]:
        cfg = {"kind": "expert", "experiment": self.experiment,
               "algo": _nested_record(self.algo, "algo", self.unrecorded), "reward": self.reward,
               "env": self.env.to_record(), "total_timesteps": self.total_timesteps, "seed": self.seed,
               "profile": self.profile, "checkpoint_every": self.checkpoint_every}
        if self.selection is not None:
            cfg["selection"] = self.selection.to_record()
        if self.trainer != "sb3":
            cfg["trainer"] = self.trainer
        return cfg

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> ExpertSpec:
        kw = cls._read(d)
        kw["algo"], unrecorded = _nested(AlgoSpec, "an expert's algo", d["algo"], "algo")
        if "selection" in kw:
            kw["selection"] = Selection.from_record(kw["selection"])
        return cls(**kw, unrecorded=unrecorded)


@dataclass(frozen=True)
class EvaluationSpec(_Spec):
    """An evaluation of a controller (``controller``) or of a trained run (``policy_run``) from the six states."""

    experiment: str
    controller: str | None
    policy_run: int | None
    env: EnvRecord
    horizon_s: float
    deterministic: bool = True
    policy_step: int | None = None  # recorded only when given, so evaluations of the handed-on model keep theirs

    KIND: ClassVar[str] = "evaluation"
    REQUIRED: ClassVar[frozenset[str]] = frozenset({"experiment", "controller", "policy_run", "env", "horizon_s",
                                                    "deterministic"})
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"policy_step"})

    def to_record(self) -> dict[str, Any]:
        cfg = {"kind": "evaluation", "experiment": self.experiment, "controller": self.controller,
               "policy_run": self.policy_run, "env": self.env.to_record(), "horizon_s": self.horizon_s,
               "deterministic": self.deterministic}
        if self.policy_step is not None:
            cfg["policy_step"] = int(self.policy_step)
        return cfg

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> EvaluationSpec:
        return cls(**cls._read(d))


@dataclass(frozen=True)
class RolloutSpec(_Spec):
    """Demonstrations: a finished expert's (``expert_run``) or a controller's (``controller``)."""

    experiment: str
    expert_run: int | None
    episodes: int | None
    timesteps: int | None
    seed: int
    env: EnvRecord
    deterministic: bool = True
    controller: str | None = None  # recorded only for a controller's rollouts
    expert_step: int | None = None  # recorded only when given, so rollouts of the model keep their identity

    KIND: ClassVar[str] = "rollout"
    REQUIRED: ClassVar[frozenset[str]] = frozenset({"experiment", "expert_run", "episodes", "timesteps", "seed",
                                                    "deterministic", "env"})
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"controller", "expert_step"})

    def to_record(self) -> dict[str, Any]:
        cfg: dict[str, Any] = {"kind": "rollout", "experiment": self.experiment, "expert_run": self.expert_run}
        if self.controller is not None:
            cfg["controller"] = self.controller
        cfg.update({"episodes": self.episodes, "timesteps": self.timesteps, "seed": self.seed,
                    "deterministic": self.deterministic, "env": self.env.to_record()})
        if self.expert_step is not None:
            cfg["expert_step"] = int(self.expert_step)
        return cfg

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> RolloutSpec:
        return cls(**cls._read(d))


#: a learner's generator trainer -> the Adam its update is computed with: SB3's own (per tensor, alone
#: or in lockstep) or PyTorch's fused kernel (LeanSAC's, alone or in lockstep). GAIL-PPO and BC
#: learners record no trainer (SB3's / imitation's own: per tensor).
ADAM_OF_LEARNER_TRAINER = {"sb3": "per-tensor", "lean-sb3adam": "per-tensor", "lockstep-sb3adam": "per-tensor",
                           "lean": "fused", "lockstep": "fused"}
#: a lockstep learner's trainer -> the single run's generator it builds (whose models
#: :class:`~capctl.agents.lockstep.LockstepSAC` stacks; their optimizers say its Adam)
LOCKSTEP_GENERATOR = {"lockstep": "lean", "lockstep-sb3adam": "lean-sb3adam"}


@dataclass(frozen=True)
class LearnerSpec(_Spec):
    """A GAIL learner (``learner`` the generator, SAC or PPO) or a BC learner of a rollout run's demonstrations."""

    method: str  # "gail" | "bc"
    learner: str | None  # GAIL's generator; None for BC
    experiment: str
    rollout_run: int
    expert_run: int | None
    expert_buffer: int | None  # expert transitions used (None: all)
    seed: int
    profile: str
    total_timesteps: int | None  # None for BC (epochs: ``imitation.bc_epochs``)
    algo: AlgoSpec
    imitation: ImitationSpec
    env: EnvRecord
    checkpoint_every: int
    expert_controller: str | None = None  # recorded only when set: learners of SAC experts keep their identity
    trainer: str = "sb3"  # the generator's; recorded only when not SB3's own (BC: imitation's, never recorded)
    #: the weights it hands on (``learner_selection``); recorded only when set, so the learners that
    #: hand on their final weights (every learner before session 28) keep their identity
    selection: Selection | None = None
    unrecorded: frozenset[str] = field(default=frozenset(), repr=False)  # algo/imitation fields an old record lacks

    KIND: ClassVar[str] = "learner"
    REQUIRED: ClassVar[frozenset[str]] = frozenset({"method", "learner", "experiment", "rollout_run", "expert_run",
                                                    "expert_buffer", "seed", "profile", "total_timesteps", "algo",
                                                    "imitation", "env", "checkpoint_every"})
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"expert_controller", "trainer", "selection"})

    def to_record(self) -> dict[str, Any]:
        cfg = {"kind": "learner", "method": self.method, "learner": self.learner, "experiment": self.experiment,
               "rollout_run": self.rollout_run, "expert_run": self.expert_run}
        if self.expert_controller is not None:
            cfg["expert_controller"] = self.expert_controller
        cfg.update({"expert_buffer": self.expert_buffer, "seed": self.seed, "profile": self.profile,
                    "total_timesteps": self.total_timesteps,
                    "algo": _nested_record(self.algo, "algo", self.unrecorded),
                    "imitation": _nested_record(self.imitation, "imitation", self.unrecorded),
                    "env": self.env.to_record(), "checkpoint_every": self.checkpoint_every})
        if self.trainer != "sb3":
            cfg["trainer"] = self.trainer
        if self.selection is not None:
            cfg["selection"] = self.selection.to_record()
        return cfg

    @property
    def adam(self) -> str:
        """The Adam the generator's update is computed with (``ADAM_OF_LEARNER_TRAINER``): learners of
        one Adam compute one update (SB3's and ``lean-sb3adam`` bit for bit, ``lockstep-sb3adam`` the
        same update stacked; ``lean`` and ``lockstep`` the same fused update, stacked or alone), those
        of the two differ in rounding from the first update on (docs/imitation.md)."""
        return ADAM_OF_LEARNER_TRAINER.get(self.trainer, self.trainer)

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> LearnerSpec:
        kw = cls._read(d)
        kw["algo"], ua = _nested(AlgoSpec, "a learner's algo", d["algo"], "algo")
        kw["imitation"], ui = _nested(ImitationSpec, "a learner's imitation", d["imitation"], "imitation")
        if "selection" in kw:
            kw["selection"] = Selection.from_record(kw["selection"])
        return cls(**kw, unrecorded=ua | ui)


RunSpec = ExpertSpec | EvaluationSpec | RolloutSpec | LearnerSpec
SPECS: dict[str, type] = {s.KIND: s for s in (ExpertSpec, EvaluationSpec, RolloutSpec, LearnerSpec)}


def spec_of(kind: str, config: Mapping[str, Any]) -> RunSpec:
    """The typed spec of a stored run of ``kind`` from its recorded ``config`` (:class:`RecordError`
    when the record does not read as one)."""
    cls = SPECS.get(kind)
    if cls is None:
        raise RecordError(f"no run spec for kind {kind!r}; known: {', '.join(SPECS)}")
    return cls.from_record(config)
