"""GAIL's generators: SB3 algorithms whose learning-rate schedule follows the learner's whole budget
(SB3 would restart the linear decay at every ``learn`` call that GAIL makes per round), saving
ordinary SB3 zips. The SAC generator trains with LeanSAC's update (:class:`LearnerSAC`; its batches
gathered from the wrapped buffer's arrays and relabeled by the same reward function), or with SB3's
own (:class:`LearnerSB3SAC`, ``--trainer sb3``); :class:`LearnerPPO` is SB3's PPO. GAIL around them:
:mod:`capctl.agents.gail`.
"""

from __future__ import annotations

import numpy as np
from imitation.policies.replay_buffer_wrapper import ReplayBufferRewardWrapper
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import ReplayBuffer

from capctl.agents.lean_sac import LeanSAC

__all__ = ["LearnerSAC", "LearnerSB3SAC", "LearnerPPO"]


class _GlobalProgress:
    """SB3's progress (and so its LR schedule) measured against the learner's whole budget."""

    global_total_timesteps: int = 0

    def _update_current_progress_remaining(self, num_timesteps: int, total_timesteps: int) -> None:
        total = self.global_total_timesteps or total_timesteps
        super()._update_current_progress_remaining(num_timesteps, total)  # type: ignore[misc]


    def _excluded_save_params(self) -> list[str]:
        # the relabeling wrapper holds the live discriminator: keep it out of the zip, which then
        # loads as an ordinary SB3 model (SAC.load / PPO.load)
        return [*super()._excluded_save_params(), "replay_buffer_class", "replay_buffer_kwargs",  # type: ignore
                "global_total_timesteps"]


class LearnerSAC(_GlobalProgress, LeanSAC):
    """The GAIL generator: LeanSAC (SB3's SAC update, less overhead) whose schedule spans all GAIL
    rounds; saves ordinary SAC zips.

    LeanSAC gathers its batch straight from the replay buffer's arrays, which would bypass the
    relabeling of imitation's ``ReplayBufferRewardWrapper``: here the arrays are those of the plain
    buffer the wrapper holds, and each batch's rewards are the wrapper's ``reward_fn`` (GAIL's
    processed reward of the current discriminator) of that batch, called as the wrapper calls it.
    """

    def batch_storage(self) -> ReplayBuffer | None:
        buf = self.replay_buffer
        if not isinstance(buf, ReplayBufferRewardWrapper):
            return super().batch_storage()
        inner = buf.replay_buffer
        if type(inner) is ReplayBuffer and not inner.optimize_memory_usage and self._vec_normalize_env is None:
            return inner
        return None

    def batch_rewards(self, obs, actions, next_obs, dones, rewards) -> np.ndarray:
        buf = self.replay_buffer
        if not isinstance(buf, ReplayBufferRewardWrapper):
            return rewards
        # the wrapper's own call (ReplayBufferRewardWrapper.sample): the same arrays, dones of shape (B, 1)
        relabeled = buf.reward_fn(state=obs, action=actions, next_state=next_obs, done=dones)
        return np.asarray(relabeled).reshape(rewards.shape)


class LearnerSB3SAC(_GlobalProgress, SAC):
    """SB3's own SAC as the GAIL generator (``capctl imitate --trainer sb3``): the schedule spans all
    GAIL rounds, batches are relabeled by ``ReplayBufferRewardWrapper.sample``; saves ordinary SAC zips."""


class LearnerPPO(_GlobalProgress, PPO):
    """SB3 PPO whose schedule spans all GAIL rounds; saves ordinary PPO zips."""

