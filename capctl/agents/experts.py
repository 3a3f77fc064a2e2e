"""SAC (and, for the ablation, DDPG) experts with stable-baselines3 2.2.1.

The paper's Appendix A: learning rate 1e-3 decaying linearly to 1e-4, batch 64, buffer 1e6,
learning starts 1000, train frequency 1, one gradient step, MLP policy. This module knows SB3;
it does not know the results database: progress, checkpoints and curves leave through the
plain callables of :class:`TrainHooks`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import DDPG, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from capctl.config import AlgoSpec
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.spec import SimSpec

__all__ = ["ALGORITHMS", "linear_schedule", "make_env", "build_model", "load_model", "TrainHooks", "HookDispatcher",
           "train"]

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ddpg": DDPG, "ppo": PPO}
LOSS_KEYS = ("train/actor_loss", "train/critic_loss", "train/ent_coef", "train/ent_coef_loss", "train/loss",
             "train/policy_gradient_loss", "train/value_loss")


def linear_schedule(start: float, end: float) -> Callable[[float], float]:
    """SB3 schedule: ``start`` at progress_remaining = 1, ``end`` at 0 (paper: 1e-3 -> 1e-4)."""

    def schedule(progress_remaining: float) -> float:
        return end + (start - end) * progress_remaining

    return schedule


def make_env(spec: SimSpec) -> Monitor:
    """The training env: the task plus SB3's Monitor (episode reward and length in ``info``)."""
    return Monitor(CapstoneAttitudeEnv(spec=spec))


class FreshInfoVecEnv(DummyVecEnv):
    """SB3's ``DummyVecEnv`` without its ``deepcopy`` of the step infos (the lean trainers' env).

    ``CapstoneAttitudeEnv`` (behind ``Monitor``) builds a fresh info dict of fresh arrays every
    step, and the episode's perturbation constants are one read-only dict, so the copy protects
    nothing here; it cost ~0.1 ms of every step's ~0.4 ms of env-side work (profile of the N = 8
    lockstep trainer, ``docs/benchmarks.md``). Observations, rewards and dones are copied as SB3
    copies them; everything else is ``DummyVecEnv.step_wait`` as SB3 2.2.1 has it.
    """

    def step_wait(self):
        for i in range(self.num_envs):
            obs, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = self.envs[i].step(self.actions[i])
            self.buf_dones[i] = terminated or truncated
            self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                self.buf_infos[i]["terminal_observation"] = obs
                obs, self.reset_infos[i] = self.envs[i].reset()
            self._save_obs(i, obs)
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)


def _vec(env, trainer: str):
    """The lean trainers step a :class:`FreshInfoVecEnv`; SB3's own trainer keeps SB3's wrapping."""
    if trainer == "lean" and env is not None and not isinstance(env, VecEnv):
        return FreshInfoVecEnv([lambda: env])
    return env


def _algo_kwargs(algo: AlgoSpec, *, buffer_size: int | None, learning_starts: int | None) -> dict[str, Any]:
    kw: dict[str, Any] = {
        "learning_rate": linear_schedule(algo.learning_rate_start, algo.learning_rate_end),
        "batch_size": algo.batch_size,
        "gamma": algo.gamma,
        "policy_kwargs": {"net_arch": list(algo.net_arch)},
    }
    if algo.kind in ("sac", "ddpg"):
        kw.update(buffer_size=buffer_size or algo.buffer_size,
                  learning_starts=algo.learning_starts if learning_starts is None else learning_starts,
                  train_freq=algo.train_freq, gradient_steps=algo.gradient_steps, tau=algo.tau)
    else:
        kw.update(n_steps=algo.n_steps, n_epochs=algo.n_epochs)
    return kw


TRAINERS = ("sb3", "lean")


def _cls(algo: AlgoSpec, trainer: str) -> type[BaseAlgorithm]:
    if trainer not in TRAINERS:
        raise ValueError(f"unknown trainer {trainer!r}; known: {', '.join(TRAINERS)}")
    if trainer == "lean":
        if algo.kind == "ddpg":
            from capctl.agents.lean_ddpg import LeanDDPG

            return LeanDDPG
        if algo.kind != "sac":
            raise ValueError(f"the lean trainer is SAC's and DDPG's, not {algo.kind}'s")
        from capctl.agents.lean_sac import LeanSAC

        return LeanSAC
    return ALGORITHMS[algo.kind]


def build_model(algo: AlgoSpec, env, seed: int, *, buffer_size: int | None = None,
                learning_starts: int | None = None, trainer: str = "sb3") -> BaseAlgorithm:
    """A fresh SB3 model for the preset (one torch thread, CPU); ``trainer="lean"``: LeanSAC, or for
    DDPG LeanDDPG (SB3's DDPG bit for bit, ``capctl.agents.lean_ddpg``)."""
    torch.set_num_threads(1)
    kw = _algo_kwargs(algo, buffer_size=buffer_size, learning_starts=learning_starts)
    if algo.kind == "ddpg":
        kw["action_noise"] = NormalActionNoise(np.zeros(3), algo.action_noise_sigma * np.ones(3))
    return _cls(algo, trainer)("MlpPolicy", _vec(env, trainer), seed=seed, device="cpu", verbose=0, **kw)


def load_model(algo: AlgoSpec, path: Path, env=None, trainer: str = "sb3") -> BaseAlgorithm:
    """Load an SB3 zip (the caller has verified it against the database's sha256)."""
    torch.set_num_threads(1)
    sched = linear_schedule(algo.learning_rate_start, algo.learning_rate_end)
    return _cls(algo, trainer).load(path, env=_vec(env, trainer), device="cpu",
                                    custom_objects={"learning_rate": sched, "lr_schedule": sched})


@dataclass
class TrainHooks:
    """Where training reports to. Every field is optional; all are cheap to call."""

    on_progress: Callable[[int], None] | None = None  # every ~0.2 s: timesteps done
    on_episode: Callable[[int, dict[str, float]], None] | None = None  # step, {metric: value}
    on_checkpoint: Callable[[BaseAlgorithm, int], None] | None = None  # every checkpoint_every steps
    on_heartbeat: Callable[[int], None] | None = None  # every heartbeat_s seconds
    on_validate: Callable[[BaseAlgorithm, int], None] | None = None  # every validate_every steps, not at checkpoints
    checkpoint_every: int = 0
    validate_every: int = 0
    heartbeat_s: float = 10.0
    extra: dict = field(default_factory=dict)


class HookDispatcher:
    """Calls a run's :class:`TrainHooks` after each env step (SB3's callback point, before the step's
    transition is stored); shared by the SB3 callback and the lockstep trainer."""

    def __init__(self, hooks: TrainHooks) -> None:
        self.h = hooks
        self._t_progress = 0.0
        self._t_beat = time.monotonic()

    def step(self, model: BaseAlgorithm, n: int, infos, losses: Callable[[], dict[str, Any]],
             sync_weights: Callable[[], None] | None = None) -> None:
        """``sync_weights`` brings ``model``'s weights up to date (the lockstep trainer's export)
        before a checkpoint or a validation reads them."""
        h = self.h
        if h.on_episode is not None:
            for info in infos:
                ep = info.get("episode")
                if ep is not None:
                    vals = {"train/episode_reward": float(ep["r"]), "train/episode_length": float(ep["l"])}
                    for k, v in losses().items():
                        if k in LOSS_KEYS:
                            vals[k] = float(v)
                    h.on_episode(n, vals)
        if h.on_checkpoint is not None and h.checkpoint_every and n % h.checkpoint_every == 0:
            if sync_weights is not None:
                sync_weights()
            h.on_checkpoint(model, n)
        elif h.on_validate is not None and h.validate_every and n % h.validate_every == 0:
            if sync_weights is not None:
                sync_weights()
            h.on_validate(model, n)
        if h.on_progress is not None or h.on_heartbeat is not None:
            now = time.monotonic()
            if h.on_progress is not None and now - self._t_progress > 0.2:
                self._t_progress = now
                h.on_progress(n)
            if h.on_heartbeat is not None and now - self._t_beat > h.heartbeat_s:
                self._t_beat = now
                h.on_heartbeat(n)


class _HooksCallback(BaseCallback):
    def __init__(self, hooks: TrainHooks) -> None:
        super().__init__()
        self.d = HookDispatcher(hooks)

    def _on_step(self) -> bool:
        self.d.step(self.model, self.num_timesteps, self.locals.get("infos", ()),
                    lambda: self.model.logger.name_to_value)
        return True


def train(model: BaseAlgorithm, total_timesteps: int, hooks: TrainHooks | None = None) -> BaseAlgorithm:
    """Train up to ``total_timesteps`` in all (a resumed model continues its own count)."""
    remaining = total_timesteps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=_HooksCallback(hooks or TrainHooks()),
                    reset_num_timesteps=model.num_timesteps == 0, log_interval=10**9, progress_bar=False)
    return model


def policy_function(model: BaseAlgorithm) -> Callable[[np.ndarray], np.ndarray]:
    """A batched deterministic policy ``obs (N, D) -> actions (N, 3)``.

    The same actions as ``model.predict(obs, deterministic=True)`` (the action space is
    ``[-1, 1]^3``, so SB3's unscaling is the identity), without its per-call preprocessing: one
    forward pass for the whole batch of evaluation states.
    """
    policy = model.policy
    policy.set_training_mode(False)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = policy._predict(torch.as_tensor(np.asarray(obs, dtype=np.float32)), deterministic=True)
        return np.clip(a.numpy(), -1.0, 1.0)

    return act
