"""The matrix's typed settings besides the simulator's: algorithm presets, imitation settings,
profiles (budget scaling) and experiments (rows of the paper's Table 1).

Plain frozen data; :mod:`capctl.config.load` fills them from ``experiments.toml`` with file:line
errors, and :class:`~capctl.config.matrix.Matrix` holds them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["AlgoSpec", "ImitationSpec", "ProfileSpec", "ExperimentSpec", "MODEL_SELECTION", "VALIDATION_RANKS"]

#: what an expert or a GAIL learner may hand on as its model (:attr:`ProfileSpec.model_selection`,
#: :attr:`ProfileSpec.learner_selection`)
MODEL_SELECTION = ("final", "best_validation")
#: the validation metric a selection ranks by first: the duty cycle (highest; every run before the
#: field) or the RMS error (lowest); the other breaks ties, then the later step
VALIDATION_RANKS = ("duty_cycle", "rms_deg")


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


def gail_round_steps(algo: AlgoSpec, imitation: ImitationSpec) -> int:
    """Generator steps per GAIL round, the fewest a GAIL learner's budget may hold: imitation's
    ``gen_train_timesteps`` for an off-policy generator (SAC), whole rollouts of ``n_steps`` for PPO's
    (at least one, as imitation's trainer collects them)."""
    if algo.kind == "ppo":
        return max(imitation.gen_train_timesteps // algo.n_steps, 1) * algo.n_steps
    return imitation.gen_train_timesteps


# --------------------------------------------------------------------------- profiles
@dataclass(frozen=True)
class ProfileSpec:
    """Budget scaling without editing the matrix.

    ``timesteps`` replaces every experiment's budget; else ``timesteps_scale`` multiplies it.
    ``eval_horizon_s`` / ``max_episode_steps`` override the experiment's where set.

    ``model_selection`` decides which weights an expert run hands on as its model: ``"final"``
    (the last update's) or ``"best_validation"``: the checkpoint (or final model) whose
    deterministic policy scores best from ``validation_states`` (default: ``eval_states``) *validation*
    initial states, drawn from
    ``validation_seed`` (never the evaluation states), over ``validation_horizon_s``
    (``validation_rank``: highest duty cycle, then lowest RMS error, then the later step; or with
    ``"rms_deg"`` lowest RMS first). See ``docs/choices.md``.
    ``validation_every`` (steps; 0: at the checkpoints only) also scores the policy between
    checkpoints and keeps the weights of a step only while it is the best so far, as SB3's
    ``EvalCallback`` keeps its best model.

    ``learner_selection`` is the same choice for a GAIL learner (``"final"`` or ``"best_validation"``,
    from the same validation states): its checkpoints and final weights are scored when it finishes
    (never between checkpoints). A BC learner has one policy and hands it on.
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
    #: how many validation states (0: the experiment's ``eval_states``, six; recorded with a run only when set)
    validation_states: int = 0
    #: the validation metric that ranks weights first (:data:`VALIDATION_RANKS`; the other breaks ties,
    #: then the later step); recorded with a run only when not ``"duty_cycle"``
    validation_rank: str = "duty_cycle"
    learner_selection: str = "final"
    #: the discount of every algorithm preset under this profile (None: the preset's own, SB3's default)
    gamma: float | None = None
    #: ((experiment key, budget), ...): an experiment's budget under this profile in place of
    #: ``timesteps`` / ``timesteps_scale`` (``[profiles.P.experiment_timesteps]``: "6" = 1200000), for
    #: an experiment measured to need more than the profile gives the others
    experiment_timesteps: tuple[tuple[str, int], ...] = ()

    def budget(self, paper_timesteps: int, experiment: str | None = None) -> int:
        """The budget (expert and GAIL learner steps) of an experiment under this profile: its own entry
        of ``experiment_timesteps`` (``experiment``: its key), else ``timesteps``, else the paper's
        ``paper_timesteps`` times ``timesteps_scale``."""
        own = dict(self.experiment_timesteps).get(experiment) if experiment is not None else None
        if own is not None:
            return own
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
