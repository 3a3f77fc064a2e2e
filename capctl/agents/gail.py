"""GAIL learners: imitation 1.0.1's GAIL with SAC or PPO as generator, a round at a time, checkpointed.

Two things imitation's ``AdversarialTrainer`` gets wrong for an off-policy generator, set here on
purpose (see ``docs/imitation.md``):

* ``gen_train_timesteps`` defaults to one environment step per round for off-policy algorithms;
  we train the generator for ``gen_train_timesteps`` steps per round and let the discriminator
  draw from the last ``gen_replay_buffer_capacity`` generator samples.
* SAC's replay buffer keeps the reward that the discriminator gave at collection time; we wrap it
  in ``ReplayBufferRewardWrapper`` so every sampled batch is relabeled with GAIL's *current*
  processed reward (``gail.reward_train.predict_processed``, via :class:`ProcessedReward`); the
  reward at collection time is then never read, so it is not computed (:func:`not_computed`).

The generators (SB3's SAC, LeanSAC's update, PPO, each with the schedule of the whole budget) are
:mod:`capctl.agents.generators`; ``build_gail`` picks one (``trainer``). Several GAIL-SAC learners
train in lockstep in ``capctl.agents.gail_lockstep``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces as gym_spaces
from imitation.algorithms.adversarial.gail import GAIL
from imitation.data import rollout as im_rollout
from imitation.data.types import Transitions
from imitation.policies.replay_buffer_wrapper import ReplayBufferRewardWrapper
from imitation.rewards.reward_nets import BasicRewardNet
from imitation.util import logger as im_logger
from imitation.util import networks
from imitation.util.networks import RunningNorm
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file, recursive_setattr, save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv

from capctl.agents.experts import linear_schedule
from capctl.agents.generators import LearnerPPO, LearnerSAC, LearnerSB3SAC
from capctl.agents.rollouts import make_venv
from capctl.config import AlgoSpec, ImitationSpec, gail_round_steps
from capctl.sim.spec import SimSpec

__all__ = ["GailLearner", "build_gail", "GAIL_TRAINERS", "ProcessedReward"]


class _TrueRewardCallback(BaseCallback):
    """Reports the true env reward (the refined reward, via Monitor) of each learner episode."""

    def __init__(self, on_episode: Callable[[int, dict[str, float]], None] | None) -> None:
        super().__init__()
        self.on_episode = on_episode

    def _on_step(self) -> bool:
        if self.on_episode is not None:
            for info in self.locals.get("infos", ()):
                ep = info.get("episode")
                if ep is not None:
                    self.on_episode(self.num_timesteps, {"train/true_episode_reward": float(ep["r"]),
                                                         "train/episode_length": float(ep["l"])})
        return True


class ProcessedReward:
    """GAIL's processed reward, exactly ``reward_train.predict_processed``, minus its overhead.

    imitation's ``predict_th`` switches the whole reward net to eval mode and back on every call
    (a recursive ``Module.train``), which costs more than the net itself at SAC's batch of 64.
    capctl keeps the reward net in eval mode between discriminator updates (imitation's
    ``networks.training`` context restores that mode after each update), so the switch is not
    needed; when the net is found in training mode this falls back to ``predict_processed``. Its
    ``preprocess`` looks the net's device up by walking its parameters, four times a call; for flat
    ``Box`` spaces on the CPU (this task's) the conversion it makes is done here directly: each array
    as a tensor (copied when read-only, as ``safe_to_tensor`` does), cast to float32.
    """

    def __init__(self, reward_train) -> None:
        self.net = reward_train
        spaces_ = (reward_train.observation_space, reward_train.action_space)
        self.direct = (all(isinstance(sp, gym_spaces.Box) and not is_image_space(sp) for sp in spaces_)
                       and all(p.device.type == "cpu" for p in reward_train.parameters()))

    def __call__(self, state, action, next_state, done) -> np.ndarray:
        if self.net.training:
            return self.net.predict_processed(state, action, next_state, done)
        if self.direct:
            s, a, ns, d = (_as_float_tensor(x) for x in (state, action, next_state, done))
        else:
            s, a, ns, d = self.net.preprocess(state, action, next_state, done)
        with torch.no_grad():
            return self.net(s, a, ns, d).cpu().numpy()


def _as_float_tensor(x) -> torch.Tensor:
    """What ``RewardNet.preprocess`` makes of an array of a flat Box space on the CPU."""
    if isinstance(x, np.ndarray) and not x.flags.writeable:
        x = x.copy()
    return torch.as_tensor(x).float()


@dataclass
class GailLearner:
    """A GAIL trainer, its generator and env; ``round()`` is one generator + discriminator round."""

    trainer: GAIL
    gen: SAC | PPO
    venv: DummyVecEnv
    cfg: ImitationSpec
    reward_fn_holder: dict

    def round(self, on_episode=None) -> dict[str, float]:
        """Generator for ``gen_train_timesteps`` steps (imitation's own ``train_gen``), then the
        discriminator updates; its stats. ``train_gen`` passes ``gen_callback`` to the generator's
        ``learn`` (a ``callback`` in its ``learn_kwargs`` would be a duplicate keyword), so the episode
        callback rides along in ``gen_callback`` for this round and is taken off again after it."""
        cb = _TrueRewardCallback(on_episode)
        own = self.trainer.gen_callback
        self.trainer.gen_callback = [cb] if own is None else [own, cb]
        try:
            self.trainer.train_gen()
        finally:
            self.trainer.gen_callback = own
        return self._discriminator_updates()

    def train_discriminator(self) -> dict[str, float]:
        """The second half of a round for a generator that was stepped outside ``train_gen`` (the
        lockstep learners step their generators together, :mod:`capctl.agents.gail_lockstep`): the
        generator's new trajectories into the discriminator's buffer as ``train_gen`` does after its
        ``learn``, then the updates. Here imitation offers no public call: ``train_gen`` always runs
        one generator's ``learn`` first, so its tail (the round counter, the fixed-horizon check, the
        store into the discriminator's buffer) is repeated on imitation's private members."""
        self.trainer._global_step += 1  # imitation's round counter (train_gen's own; logging only)
        gen_trajs, ep_lens = self.trainer.venv_buffering.pop_trajectories()
        self.trainer._check_fixed_horizon(ep_lens)  # private: train_gen's check, kept for its warning
        if gen_trajs:  # private: train_gen stores into this buffer; there is no public way to
            self.trainer._gen_replay_buffer.store(im_rollout.flatten_trajectories_with_rew(gen_trajs))
        return self._discriminator_updates()

    def _discriminator_updates(self) -> dict[str, float]:
        """``n_disc_updates_per_round`` discriminator updates (imitation's public ``train_disc``)."""
        stats: dict[str, list[float]] = {}
        for _ in range(self.trainer.n_disc_updates_per_round):
            with networks.training(self.trainer.reward_train):
                for k, v in self.trainer.train_disc().items():
                    stats.setdefault(k, []).append(float(v))
        return {f"disc/{k}": float(np.mean(v)) for k, v in stats.items()}

    def reward(self, obs, acts, next_obs, dones) -> np.ndarray:
        """GAIL's current processed reward (what SAC's sampled batches are relabeled with)."""
        return self.trainer.reward_train.predict_processed(obs, acts, next_obs, dones)

    # A checkpoint is three files: the generator's SB3 zip (``gen.save``), the discriminator and, for
    # SAC, the generator's replay buffer. imitation has no public accessor for the discriminator's
    # network and optimiser as it trains them (``_reward_net``, ``_disc_opt``): they are reached here only.
    def save_discriminator(self, path: Path) -> None:
        """The discriminator's weights and its optimiser's state (a plain tensor file)."""
        torch.save({"reward_net": self.trainer._reward_net.state_dict(),
                    "disc_opt": self.trainer._disc_opt.state_dict()}, path)

    def load_discriminator(self, path: Path) -> None:
        state = torch.load(path, weights_only=True)
        self.trainer._reward_net.load_state_dict(state["reward_net"])
        self.trainer._disc_opt.load_state_dict(state["disc_opt"])

    def load_generator(self, path: Path, step: int) -> None:
        """The generator's state from its checkpoint zip, as ``SAC.load`` would restore it into the
        model imitation already wraps: its networks' and optimizers' state dicts (``set_parameters``),
        the torch variables saved beside them, its update count, and its step count set to ``step``.

        ``set_parameters`` alone loads the state dicts only (``get_parameters``' contents): SAC's
        tuned entropy coefficient (``log_ent_coef``, a torch variable of the zip) would stay at the
        fresh model's 1.0 while its Adam moments came back, so a resumed learner restarted its
        entropy coefficient at every resume (until session 24; ``docs/results.md``). Variables are
        set through ``.data``, as SB3's ``load`` sets them: the optimizer that steps one keeps its tensor.
        """
        data, params, variables = load_from_zip_file(str(path), device="cpu")
        self.gen.set_parameters(params, exact_match=True, device="cpu")
        for name, value in (variables or {}).items():
            if value is not None:
                recursive_setattr(self.gen, f"{name}.data", value.data)
        if data is not None and "_n_updates" in data:
            self.gen._n_updates = int(data["_n_updates"])
        self.gen.num_timesteps = step

    def save_replay_buffer(self, path: Path) -> None:
        """The SAC generator's replay buffer (the one inside imitation's ReplayBufferRewardWrapper)."""
        save_to_pkl(path, self.gen.replay_buffer.replay_buffer)

    def load_replay_buffer(self, path: Path) -> None:
        self.gen.replay_buffer.replay_buffer = load_from_pkl(path)


GAIL_TRAINERS = {"sac": ("lean", "lean-sb3adam", "sb3"), "ppo": ("sb3",)}


def build_gail(algo: AlgoSpec, learner: str, spec: SimSpec, demos: Transitions, cfg: ImitationSpec, *,
               seed: int, total_timesteps: int, log_dir: Path, buffer_size: int | None = None,
               learning_starts: int | None = None, trainer: str = "lean") -> GailLearner:
    """imitation's GAIL around an SB3 generator with the expert's hyperparameters.

    ``trainer`` is the SAC generator's update: ``"lean"`` (:class:`LearnerSAC`, LeanSAC's, with
    PyTorch's fused Adam), ``"lean-sb3adam"`` (LeanSAC's with SB3's own per-tensor Adam: SB3's
    learner bit for bit, ``tests/test_gail_trainers.py``) or ``"sb3"`` (:class:`LearnerSB3SAC`,
    SB3's own ``SAC.train``); PPO has SB3's only.
    """
    if learner in GAIL_TRAINERS and trainer not in GAIL_TRAINERS[learner]:
        raise ValueError(f"the GAIL-{learner} generator trains with {', '.join(GAIL_TRAINERS[learner])}, "
                         f"not {trainer!r}")
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)  # imitation's buffers draw from numpy's global generator
    lean = trainer in ("lean", "lean-sb3adam")
    venv = make_venv(spec, seed, fresh_infos=learner == "sac" and lean)
    sched = linear_schedule(algo.learning_rate_start, algo.learning_rate_end)
    holder: dict[str, Any] = {}

    def relabel(state, action, next_state, done):
        return holder["fn"](state, action, next_state, done)

    common = dict(learning_rate=sched, batch_size=algo.batch_size, gamma=algo.gamma, seed=seed, device="cpu",
                  verbose=0, policy_kwargs={"net_arch": list(algo.net_arch)})
    if learner == "sac":
        if trainer == "lean-sb3adam":  # Adam as SB3 makes it (LeanSAC's default is the fused kernel)
            common["policy_kwargs"] = {**common["policy_kwargs"], "optimizer_kwargs": {"fused": False}}
        gen: SAC | PPO = (LearnerSAC if lean else LearnerSB3SAC)(
            "MlpPolicy", venv, buffer_size=buffer_size or algo.buffer_size,
            learning_starts=algo.learning_starts if learning_starts is None else learning_starts,
            train_freq=algo.train_freq, gradient_steps=algo.gradient_steps, tau=algo.tau,
            replay_buffer_class=ReplayBufferRewardWrapper,
            replay_buffer_kwargs={"replay_buffer_class": ReplayBuffer, "reward_fn": relabel}, **common)
    elif learner == "ppo":
        gen = LearnerPPO("MlpPolicy", venv, n_steps=algo.n_steps, n_epochs=algo.n_epochs, **common)
    else:
        raise ValueError(f"unknown learner {learner!r}")
    gen.global_total_timesteps = total_timesteps
    reward_net = BasicRewardNet(venv.observation_space, venv.action_space, hid_sizes=cfg.reward_net_hidden,
                                normalize_input_layer=RunningNorm)
    logger = im_logger.configure(str(log_dir), format_strs=["csv"])
    trainer = GAIL(demonstrations=demos, demo_batch_size=min(cfg.demo_batch_size, len(demos)), venv=venv,
                   gen_algo=gen, reward_net=reward_net, n_disc_updates_per_round=cfg.n_disc_updates_per_round,
                   gen_train_timesteps=gail_round_steps(algo, cfg),
                   gen_replay_buffer_capacity=cfg.gen_replay_buffer_capacity,
                   disc_opt_kwargs={"lr": cfg.disc_learning_rate}, custom_logger=logger, log_dir=str(log_dir),
                   allow_variable_horizon=True)
    trainer.reward_train.eval()  # eval between discriminator updates (see ProcessedReward)
    fast = ProcessedReward(trainer.reward_train)
    holder["fn"] = fast  # relabels every SAC batch
    if learner == "sac":  # every batch SAC samples is relabeled: the reward at collection time is never read
        trainer.venv_wrapped.reward_fn = not_computed
        trainer.gen_callback = None  # imitation's log of those rewards' episode means (NaN)
    else:  # PPO learns from the rewards its rollouts collect
        trainer.venv_wrapped.reward_fn = fast
    return GailLearner(trainer, gen, venv, cfg, holder)


def not_computed(state, action, next_state, done) -> np.ndarray:
    """The collection-time reward of a SAC generator: NaN, not GAIL's reward. SAC relabels every batch
    it samples with the discriminator of the moment (``ReplayBufferRewardWrapper.sample``, or
    ``LearnerSAC.batch_rewards``), so the reward its buffer stores is never used; computing it cost a
    reward-net pass per environment step, about 5 % of a lockstep learner's time
    (``docs/benchmarks.md``). NaN, not 0, so that a read of it could not go unnoticed."""
    return np.full(len(state), np.nan, dtype=np.float32)
