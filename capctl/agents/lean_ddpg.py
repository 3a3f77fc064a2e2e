"""A leaner DDPG update for one run: SB3 2.2.1's DDPG bit for bit, less overhead per step.

The paper's Appendix C trains DDPG experts (Lillicrap et al. 2016) as the ablation of its SAC
experts; here they are SB3's ``DDPG`` (TD3 with one critic, no target smoothing, the policy updated
every step). ``LeanDDPG`` is a subclass whose ``train`` and ``_sample_action`` compute exactly what
SB3's compute, with the per-operation overhead cut as :class:`~capctl.agents.lean_sac.LeanSAC` cuts
SAC's (one profiled SB3 DDPG step on this task: ~14 ms, of which the networks' products and their
backward pass were about 40 %; the rest was ``polyak_update``'s per-tensor loop, the per-tensor Adam,
``Module.__call__`` chains and the train/eval mode switches):

* Adam is SB3's own (per tensor, ``torch.optim.Adam`` as SB3 builds it), its operations run over the
  parameters, moments and step counts laid out in one flat buffer per optimizer
  (:class:`~capctl.agents.lean_adam._Flat`: the same element-wise operations with the same scalars);
* the Polyak update of both targets runs on flat buffers laid out as their parameters' (two
  operations per network instead of two per tensor);
* the networks' forward passes are the same ``F.linear`` / activation calls on the same layers in
  the same order, without ``Module.__call__`` chains; the actor loss's pass through the critic has
  the critic's parameters detached (SB3 computes their gradients and then throws them away);
* the target-policy noise SB3 draws and clips to zero (``target_noise_clip=0``) is still drawn and
  added, so torch's global random stream and every signed zero are SB3's;
* the replay batch is gathered straight from the buffer's arrays (SB3's own two index draws:
  LeanSAC's :class:`~capctl.agents.lean_sac.GatheredBatches`);
* no train/eval mode switch (SB3 switches the policy's actor and critic, a recursive
  ``Module.train``, to eval before every env step and back to train before every update): the fast
  path covers only plain Linear/ReLU/Tanh networks, which compute the same in both modes, so the
  policy stays in the eval mode SB3's rollout collection puts it in (and any later switch of SB3's
  is skipped when the mode would not change);
* losses stay tensors until the logger's values are read.

Unlike LeanSAC it does not flush denormal floats to zero: Adam's moments of this DDPG reach
float32's denormal range within a few hundred updates (3e-39 in the actor's second layer after 600),
and flushing them would part the run from SB3's, while it bought nothing measurable here
(``bench/bench_lean.py --algo ddpg``).

So the result is SB3's DDPG, bit for bit: ``tests/test_lean_ddpg.py`` trains both from one seed,
through a save and a load, and compares every parameter, target, Adam moment and step count with
``torch.equal``.
Saved models are ordinary SB3 DDPG zips (``DDPG.load`` reads them). A policy this fast path does not
know (a features extractor other than SB3's flatten, batch normalisation, ...) trains with SB3's own
``train``.
"""

from __future__ import annotations

import types

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn
from torch.nn import functional as F

from capctl.agents.lean_adam import _LeanAdam, flat_targets
from capctl.agents.lean_sac import GatheredBatches, _LazyMean, _mlp, _mlp_frozen, _set_training_mode_if_changed

__all__ = ["LeanDDPG"]

_PLAIN_LAYERS = (nn.Linear, nn.ReLU, nn.Tanh)


class LeanDDPG(GatheredBatches, DDPG):
    """SB3 DDPG with a lean ``train`` and ``_sample_action`` (see the module docstring)."""

    def _setup_model(self) -> None:
        super()._setup_model()
        # SB3's collect_rollouts sets eval mode before every env step: a no-op when already there
        # (TD3's policy switches its actor and critic, as SAC's does)
        self.policy.set_training_mode = types.MethodType(_set_training_mode_if_changed, self.policy)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_lean_cache"]

    # -- what the fast path covers -------------------------------------------------------------
    def _fast_path(self) -> bool:
        """The MLP policy SB3 builds for DDPG on a flat observation: plain Linear/ReLU/Tanh layers,
        SB3's flatten extractor, no normalisation layers, a Box action space."""
        p = self.policy
        nets = [p.actor.mu, p.actor_target.mu, *p.critic.q_networks, *p.critic_target.q_networks]
        return (isinstance(self.action_space, spaces.Box)
                and all(isinstance(m.features_extractor, FlattenExtractor)
                        for m in (p.actor, p.actor_target, p.critic, p.critic_target))
                and all(isinstance(net, nn.Sequential) and all(type(layer) in _PLAIN_LAYERS for layer in net)
                        for net in nets)
                and not self.actor_batch_norm_stats and not self.critic_batch_norm_stats)

    def _lists(self) -> dict:
        """Parameter lists, built once per set of networks (rebuilt after a load)."""
        cache = getattr(self, "_lean_cache", None)
        if cache is None or cache["critic"] is not self.critic or cache["actor"] is not self.actor:
            cache = {"critic": self.critic, "actor": self.actor, "fast": self._fast_path(),
                     "critic_params": list(self.critic.parameters()),
                     "critic_targets": list(self.critic_target.parameters()),
                     "actor_params": list(self.actor.parameters()),
                     "actor_targets": list(self.actor_target.parameters()),
                     "critic_flat": None, "actor_flat": None}
            self._lean_cache = cache
        return cache

    # -- acting --------------------------------------------------------------------------------
    def _sample_action(self, learning_starts: int, action_noise=None, n_envs: int = 1):
        """SB3's ``_sample_action`` with ``predict``'s work done directly: the same actor pass on the
        observation as float32, the same unscale / scale / noise / clip / unscale in numpy."""
        if self.num_timesteps < learning_starts or self._last_obs is None or not self._lists()["fast"]:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        with th.no_grad():
            obs = th.as_tensor(np.asarray(self._last_obs, dtype=np.float32))
            actions = _mlp(self.actor.mu, th.flatten(obs, 1))
        unscaled = self.policy.unscale_action(actions.numpy().reshape((-1, *self.action_space.shape)))
        scaled = self.policy.scale_action(unscaled)
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled), scaled

    # -- learning ------------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        c = self._lists()
        if not c["fast"]:
            return super().train(gradient_steps, batch_size)
        return self._train(gradient_steps, batch_size, c)

    def _polyak(self, c: dict, which: str, opt: _LeanAdam) -> None:
        params, targets = c[f"{which}_params"], c[f"{which}_targets"]
        buf, c[f"{which}_flat"] = flat_targets(c[f"{which}_flat"], opt.flat, params, targets)
        if buf is not None:  # polyak_update per element, on the flat buffers
            buf.mul_(1 - self.tau).add_(opt.flat.p, alpha=self.tau)
        else:
            th._foreach_mul_(targets, 1 - self.tau)
            th._foreach_add_(targets, params, alpha=self.tau)

    def _train(self, gradient_steps: int, batch_size: int, c: dict) -> None:
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_opt, critic_opt = _LeanAdam(self.actor.optimizer), _LeanAdam(self.critic.optimizer)
        actor, actor_target, critic, critic_target = self.actor, self.actor_target, self.critic, self.critic_target
        actor_losses, critic_losses = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self._sample_fast(batch_size)
            obs, next_obs = th.flatten(data.observations, 1), th.flatten(data.next_observations, 1)
            with th.no_grad():
                # SB3's target-policy noise: drawn from torch's global stream, clipped to +-0 for DDPG
                noise = data.actions.clone().normal_(0, self.target_policy_noise)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (_mlp(actor_target.mu, next_obs) + noise).clamp(-1, 1)
                x = th.cat([next_obs, next_actions], dim=1)
                next_q = th.cat(tuple(_mlp(q, x) for q in critic_target.q_networks), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                target_q = data.rewards + (1 - data.dones) * self.gamma * next_q

            x = th.cat([obs, data.actions], dim=1)
            critic_loss = sum(F.mse_loss(_mlp(q, x), target_q) for q in critic.q_networks)
            critic_losses.append(critic_loss.detach())
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()

            if self._n_updates % self.policy_delay == 0:
                # q1_forward with the critic's parameters detached: the actor's gradient is the same
                q1 = _mlp_frozen(critic.q_networks[0], th.cat([obs, _mlp(actor.mu, obs)], dim=1))
                actor_loss = -q1.mean()
                actor_losses.append(actor_loss.detach())
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()
                with th.no_grad():  # polyak_update(critic -> target), then (actor -> target)
                    self._polyak(c, "critic", critic_opt)
                    self._polyak(c, "actor", actor_opt)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", _LazyMean(actor_losses))
        self.logger.record("train/critic_loss", _LazyMean(critic_losses))
