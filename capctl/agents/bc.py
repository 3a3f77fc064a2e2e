"""Behaviour cloning (imitation's BC, the paper's foil) from the same demonstrations: its policy
network (an SB3 ``ActorCriticPolicy``), trained, saved as weights only and loaded, and as a
batched deterministic policy function.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from imitation.algorithms import bc as bc_algo
from imitation.data.types import Transitions
from imitation.util import logger as im_logger
from stable_baselines3.common.policies import ActorCriticPolicy

from capctl.agents.experts import policy_function
from capctl.agents.rollouts import subset
from capctl.config import ImitationSpec
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.spec import SimSpec

__all__ = ["bc_policy", "train_bc", "save_bc_policy", "load_bc_policy", "bc_policy_function"]


def bc_policy(spec: SimSpec, cfg: ImitationSpec) -> ActorCriticPolicy:
    """The BC policy network (an SB3 ActorCriticPolicy), untrained."""
    env = CapstoneAttitudeEnv(spec=spec)
    try:
        return ActorCriticPolicy(env.observation_space, env.action_space,
                                 lr_schedule=lambda _: cfg.bc_learning_rate, net_arch=list(cfg.bc_net_arch))
    finally:
        env.close()


def save_bc_policy(policy: ActorCriticPolicy, path: Path) -> None:
    """Weights only (a plain tensor file: loading it runs no pickled code)."""
    torch.save(policy.state_dict(), path)


def load_bc_policy(spec: SimSpec, cfg: ImitationSpec, path: Path) -> ActorCriticPolicy:
    policy = bc_policy(spec, cfg)
    policy.load_state_dict(torch.load(path, weights_only=True, map_location="cpu"))
    return policy


def bc_policy_function(policy: ActorCriticPolicy) -> Callable[[np.ndarray], np.ndarray]:
    """The batched deterministic policy of a BC network (:func:`capctl.agents.experts.policy_function`,
    which takes an algorithm: anything with a ``.policy``)."""
    return policy_function(SimpleNamespace(policy=policy))  # type: ignore[arg-type]


def train_bc(spec: SimSpec, demos: Transitions, cfg: ImitationSpec, *, seed: int, log_dir: Path,
             on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> ActorCriticPolicy:
    """imitation's behaviour cloning from the same demonstrations (the paper's foil, measured)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)
    policy = bc_policy(spec, cfg)
    logger = im_logger.configure(str(log_dir), format_strs=["csv"])
    trainer = bc_algo.BC(observation_space=policy.observation_space, action_space=policy.action_space,
                         demonstrations=demos, rng=np.random.default_rng(seed), policy=policy,
                         batch_size=min(cfg.bc_batch_size, len(demos)), custom_logger=logger)
    epoch = [0]
    t0 = time.perf_counter()
    probe = subset(demos, np.random.default_rng(seed).choice(len(demos), size=min(len(demos), 2048),
                                                               replace=False))
    obs_t = torch.as_tensor(np.array(probe.obs, dtype=np.float32))
    acts_t = torch.as_tensor(np.array(probe.acts, dtype=np.float32))

    def end_epoch() -> None:
        epoch[0] += 1
        if on_epoch is not None:
            with torch.no_grad():
                m = trainer.loss_calculator(trainer.policy, obs_t, acts_t)
            on_epoch(epoch[0], {"bc/loss": float(m.loss), "bc/neglogp": float(m.neglogp),
                                "bc/entropy": float(m.entropy) if m.entropy is not None else float("nan"),
                                "bc/wall_s": time.perf_counter() - t0})

    trainer.train(n_epochs=cfg.bc_epochs, on_epoch_end=end_epoch, progress_bar=False, log_interval=10**9)
    return trainer.policy
