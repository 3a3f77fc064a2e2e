"""A leaner SAC update for one run: SB3 2.2.1's algorithm and model format, less overhead per step.

``LeanSAC`` is a subclass of SB3's ``SAC`` whose ``train`` computes exactly the same update (the
paper's SAC, Haarnoja et al. 2018, as SB3 implements it: twin critics, entropy coefficient tuned
against ``target_entropy``, Polyak-averaged targets) with the per-operation overhead cut:

* the target update is two fused ``torch._foreach_*`` calls instead of two ops per tensor;
* no ``.item()`` host round trips per gradient step: losses stay tensors and are converted only
  when the logger's values are read;
* no train/eval mode switch for the MLP policies, whose layers compute the same in both modes (SB3
  switches the whole policy, a recursive ``Module.train``, to eval before every env step and back to
  train before every update); a policy with dropout or normalisation layers still switches, and
  only when the mode really changes;
* parameter lists built once; Adam's fused kernel called on the optimizers' own state without the
  ``Optimizer.step`` / ``zero_grad`` wrappers (``_LeanAdam``), ReLU in place;
* the replay batch gathered straight from the buffer's arrays (SB3's own index draws);
* the actor loss's pass through the critics with their parameters detached (SB3 computes the
  critic-weight gradients of the actor loss and then throws them away);
* the actor's squashed-Gaussian sample and log-probability, and the critics' forward passes, are
  the same operations on the same layers in the same order (the same random draws too), without
  building a ``torch.distributions.Normal`` and a chain of ``Module.__call__`` per step;
* denormal floats flushed to zero while the update runs (:func:`denormals_flushed`): after a few
  hundred updates on this task some products fall below float32's smallest normal number, which
  x86 CPUs compute in microcode, tens of times slower (TensorFlow and XLA flush them by default).

Saved models are ordinary SB3 SAC zips (``SAC.load`` reads them). The test suite checks that one
update from the same parameters, optimizer state and batch gives SB3's new parameters.
"""

from __future__ import annotations

import contextlib
import math
import types
from collections.abc import Iterator

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn
from torch.nn import functional as F

from capctl.agents.lean_adam import _Flat, _LeanAdam, flat_targets


@contextlib.contextmanager
def denormals_flushed() -> Iterator[bool]:
    """Denormal floats flushed to zero (x86's FTZ and DAZ) on this thread while the block runs.

    The update's values change only where a float32 result or input lies below 1.18e-38 (it becomes
    0), far below any tolerance of the tests against SB3's update; the speed does not: each denormal
    operand or result of a product costs a microcode assist (``docs/benchmarks.md``: a lockstep
    update of N = 8 runs, 35 ms with them against 23-27 ms flushed, after ~700 updates). Off again
    on the way out, so the simulator and everything else in the process compute as they would
    without capctl (it assumes the process did not turn flushing on itself). Yields whether the CPU
    supports it (``torch.set_flush_denormal``); where it does not, nothing changes.
    """
    on = th.set_flush_denormal(True)
    try:
        yield on
    finally:
        if on:
            th.set_flush_denormal(False)


def _set_training_mode_if_changed(policy, mode: bool) -> None:
    """``SACPolicy.set_training_mode``, skipped when the policy, its actor and critics are in ``mode``
    already (bound to the policy instance; a deep copy rebinds it to the copy)."""
    if policy.training == mode and policy.actor.training == mode and policy.critic.training == mode:
        return
    type(policy).set_training_mode(policy, mode)


_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
_SQUASH_EPS = 1e-6  # SB3's SquashedDiagGaussianDistribution.epsilon


def _act(layer: nn.Module, x: th.Tensor) -> th.Tensor:
    """A non-linear layer; ReLU in place (on a linear layer's fresh output: the same values, one
    allocation less; its backward needs only its result)."""
    return F.relu_(x) if type(layer) is nn.ReLU else layer(x)


def _mlp(seq: nn.Sequential, x: th.Tensor) -> th.Tensor:
    for layer in seq:
        x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else _act(layer, x)
    return x


def _mlp_frozen(seq: nn.Sequential, x: th.Tensor) -> th.Tensor:
    """``_mlp`` with the layers' parameters detached: gradients flow to the input only."""
    for layer in seq:
        x = (F.linear(x, layer.weight.detach(), layer.bias.detach()) if isinstance(layer, nn.Linear)
             else _act(layer, x))
    return x


__all__ = ["LeanSAC"]


class _LazyMean:
    """A logged value kept as tensors until read (``float()``), so logging costs no host sync."""

    __slots__ = ("_ts",)

    def __init__(self, ts: list[th.Tensor]) -> None:
        self._ts = ts

    def __float__(self) -> float:
        return float(th.stack(self._ts).mean()) if len(self._ts) > 1 else float(self._ts[0])

    def __array__(self, dtype=None, copy=None):
        return np.asarray(float(self), dtype=dtype)

    def __repr__(self) -> str:
        return repr(float(self))

    # arithmetic reads the value: imitation's logger averages what is logged inside its
    # ``accumulate_means`` (SB3's ``record_mean``: old * n / (n + 1) + value / (n + 1))
    def __truediv__(self, other):
        return float(self) / other

    def __mul__(self, other):
        return float(self) * other

    __rmul__ = __mul__

    def __add__(self, other):
        return float(self) + other

    __radd__ = __add__


class GatheredBatches:
    """Replay batches gathered straight from a plain buffer's arrays (a mixin of the lean off-policy
    trainers, LeanSAC and LeanDDPG, before their SB3 class): ``_sample_fast`` is ``ReplayBuffer.sample``
    with the same two index draws and rows, without its per-array tensor copies."""

    def batch_storage(self) -> ReplayBuffer | None:
        """The plain ``ReplayBuffer`` whose arrays the lean update gathers its batches from; None
        where only the buffer's own ``sample`` will do (memory-optimised buffers, VecNormalize,
        other buffer classes). A subclass whose buffer wraps a plain one returns the inner buffer."""
        buf = self.replay_buffer
        if type(buf) is ReplayBuffer and not buf.optimize_memory_usage and self._vec_normalize_env is None:
            return buf
        return None

    def batch_rewards(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, dones: np.ndarray,
                      rewards: np.ndarray) -> np.ndarray:
        """The rewards a gathered batch trains on, shape (B, 1): the stored ones. (A GAIL learner's
        generator relabels them with its discriminator's current reward.)"""
        return rewards

    def _sample_fast(self, batch_size: int):
        """``ReplayBuffer.sample``: the same two index draws from numpy's global stream, the same
        rows, without five tensor copies (one gather per array, then ``from_numpy``)."""
        buf = self.batch_storage()
        if buf is None:
            return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
        upper = buf.buffer_size if buf.full else buf.pos
        bi = np.random.randint(0, upper, size=batch_size)
        ei = np.random.randint(0, high=buf.n_envs, size=(batch_size,))
        obs, acts, next_obs = buf.observations[bi, ei, :], buf.actions[bi, ei, :], buf.next_observations[bi, ei, :]
        dones = (buf.dones[bi, ei] * (1 - buf.timeouts[bi, ei])).reshape(-1, 1)
        rewards = self.batch_rewards(obs, acts, next_obs, dones, buf.rewards[bi, ei].reshape(-1, 1))
        return ReplayBufferSamples(th.from_numpy(obs), th.from_numpy(acts), th.from_numpy(next_obs),
                                   th.from_numpy(dones), th.from_numpy(rewards))


class LeanSAC(GatheredBatches, SAC):
    """SB3 SAC with a lean ``train`` (see module docstring).

    Adam runs fused (``fused=True``, PyTorch's single-kernel CPU Adam: the same update rule as the
    per-tensor loop SB3 gets by default) unless ``policy_kwargs["optimizer_kwargs"]`` says otherwise.
    """

    def __init__(self, *args, **kwargs) -> None:
        pk = dict(kwargs.get("policy_kwargs") or {})
        pk["optimizer_kwargs"] = {"fused": True, **(pk.get("optimizer_kwargs") or {})}
        kwargs["policy_kwargs"] = pk
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        # SB3's collect_rollouts sets eval mode before every env step: a no-op when already there
        self.policy.set_training_mode = types.MethodType(_set_training_mode_if_changed, self.policy)
        if self.ent_coef_optimizer is not None:  # SB3 builds this one without optimizer_kwargs
            fused = self.policy_kwargs.get("optimizer_kwargs", {}).get("fused", False)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=fused)

    def set_parameters(self, *args, **kwargs) -> None:
        """SB3's, then the optimizers made fused again unless ``policy_kwargs`` say otherwise: loading
        an optimizer state copies the saved group options too, and a model saved by SB3's own SAC
        (whose ``policy_kwargs`` name no optimizer options) says per-tensor Adam."""
        super().set_parameters(*args, **kwargs)
        if (self.policy_kwargs.get("optimizer_kwargs") or {}).get("fused", True):
            for opt in (self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer):
                for group in getattr(opt, "param_groups", []):
                    group["fused"], group["foreach"] = True, None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_lean_params", "_lean_mode", "_lean_targets"]

    def _flat_targets(self, flat: _Flat | None, params: list[th.Tensor], targets: list[th.Tensor]) -> th.Tensor | None:
        """The critic targets as one buffer laid out as the critics' flat Adam buffer (:func:`flat_targets`)."""
        buf, self._lean_targets = flat_targets(getattr(self, "_lean_targets", None), flat, params, targets)
        return buf

    def _param_lists(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        cache = getattr(self, "_lean_params", None)
        if cache is None or cache[2] is not self.critic:  # rebuilt after load / set_parameters
            # the parameters themselves (updated under no_grad), not their ``.data``: the flat Adam of
            # ``lean-sb3adam`` moves a parameter's data into its buffer after the first step
            cache = (list(self.critic.parameters()), list(self.critic_target.parameters()), self.critic)
            self._lean_params = cache
        return cache[0], cache[1]

    def _mode_matters(self) -> bool:
        """Whether the policy computes differently in train and eval mode (dropout, normalisation
        layers); the Linear/ReLU MLPs of the paper's SAC do not."""
        cached = getattr(self, "_lean_mode", None)
        if cached is None or cached[1] is not self.policy:
            dependent = (nn.modules.dropout._DropoutNd, nn.modules.batchnorm._NormBase)
            cached = (not self._fast_path() or any(isinstance(m, dependent) for m in self.policy.modules()),
                      self.policy)
            self._lean_mode = cached
        return cached[0]

    def _fast_path(self) -> bool:
        a, c = self.actor, self.critic
        return (not self.use_sde and isinstance(a.features_extractor, FlattenExtractor)
                and isinstance(c.features_extractor, FlattenExtractor) and isinstance(a.mu, nn.Linear)
                and isinstance(a.log_std, nn.Linear) and a.action_dist.epsilon == _SQUASH_EPS)

    def _actor_log_prob(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``actor.action_log_prob(obs)``: the same ops (and draw) as SB3's squashed Gaussian."""
        a = self.actor
        latent = _mlp(a.latent_pi, th.flatten(obs, 1))
        mean = F.linear(latent, a.mu.weight, a.mu.bias)
        log_std = th.clamp(F.linear(latent, a.log_std.weight, a.log_std.bias), LOG_STD_MIN, LOG_STD_MAX)
        scale = log_std.exp()
        gauss = mean + th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_() * scale
        actions = th.tanh(gauss)
        log_prob = (-((gauss - mean) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI).sum(dim=1)
        log_prob = log_prob - th.sum(th.log(1 - actions**2 + _SQUASH_EPS), dim=1)
        return actions, log_prob

    @staticmethod
    def _q(critic, obs: th.Tensor, actions: th.Tensor, frozen: bool = False) -> tuple[th.Tensor, ...]:
        x = th.cat([th.flatten(obs, 1), actions], dim=1)
        f = _mlp_frozen if frozen else _mlp
        return tuple(f(q, x) for q in critic.q_networks)

    def _sample_action(self, learning_starts: int, action_noise=None, n_envs: int = 1):
        """SB3's ``_sample_action``, with the policy's sample taken without ``predict``'s mode switch.

        ``predict`` puts the whole policy in eval mode every step (and ``train`` back in training
        mode); for these MLPs the two modes compute the same thing, so the lean path samples with
        the same ops and the same random draw as ``actor(obs, deterministic=False)``.
        """
        if (not self._fast_path() or action_noise is not None or self.num_timesteps < learning_starts
                or self._last_obs is None):
            return super()._sample_action(learning_starts, action_noise, n_envs)
        with th.no_grad():
            obs = th.as_tensor(np.asarray(self._last_obs, dtype=np.float32), device=self.device)
            actions, _ = self._actor_log_prob(obs)
        unscaled = self.policy.unscale_action(actions.cpu().numpy().reshape((-1, *self.action_space.shape)))
        buffer_action = self.policy.scale_action(unscaled)
        return self.policy.unscale_action(buffer_action), buffer_action

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        with denormals_flushed():
            if not self._fast_path():
                return self._train_sb3_calls(gradient_steps, batch_size)
            return self._train(gradient_steps, batch_size, self._actor_log_prob, self._q, self._sample_fast)

    def _train_sb3_calls(self, gradient_steps: int, batch_size: int) -> None:
        return self._train(gradient_steps, batch_size, self.actor.action_log_prob,
                           lambda critic, o, a, frozen=False: critic(o, a),
                           lambda b: self.replay_buffer.sample(b, env=self._vec_normalize_env))

    def _train(self, gradient_steps: int, batch_size: int, log_prob_fn, q_fn, sample_fn) -> None:
        if not self.policy.training and self._mode_matters():
            self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        actor_opt, critic_opt = _LeanAdam(self.actor.optimizer), _LeanAdam(self.critic.optimizer)
        ent_opt = _LeanAdam(self.ent_coef_optimizer) if self.ent_coef_optimizer is not None else None
        params, targets = self._param_lists()
        ent_coef_losses, ent_coefs, actor_losses, critic_losses = [], [], [], []

        for gradient_step in range(gradient_steps):
            data = sample_fn(batch_size)
            if self.use_sde:
                self.actor.reset_noise()
            actions_pi, log_prob = log_prob_fn(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.detach())
                ent_opt.zero_grad()
                ent_coef_loss.backward()
                ent_opt.step()
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef)

            with th.no_grad():
                next_actions, next_log_prob = log_prob_fn(data.next_observations)
                next_q = th.cat(q_fn(self.critic_target, data.next_observations, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * self.gamma * next_q

            current_q = q_fn(self.critic, data.observations, data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
            critic_losses.append(critic_loss.detach())
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()

            # the critics' parameters detached: the actor's gradient is the same, and the critic-weight
            # gradient SB3 computes here (and zeroes before the next critic step) is skipped
            q_pi = th.cat(q_fn(self.critic, data.observations, actions_pi, frozen=True), dim=1)
            min_q_pi, _ = th.min(q_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_q_pi).mean()
            actor_losses.append(actor_loss.detach())
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()

            if gradient_step % self.target_update_interval == 0:
                with th.no_grad():  # SB3's polyak_update, fused: t <- t * (1 - tau); t <- t + tau * p
                    flat_t = self._flat_targets(critic_opt.flat, params, targets)
                    if flat_t is not None:  # the same per element, on the flat buffers
                        flat_t.mul_(1 - self.tau).add_(critic_opt.flat.p, alpha=self.tau)
                    else:
                        th._foreach_mul_(targets, 1 - self.tau)
                        th._foreach_add_(targets, params, alpha=self.tau)
                    for p, t in zip(self.batch_norm_stats, self.batch_norm_stats_target, strict=True):
                        t.copy_(p)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", _LazyMean(ent_coefs))
        self.logger.record("train/actor_loss", _LazyMean(actor_losses))
        self.logger.record("train/critic_loss", _LazyMean(critic_losses))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", _LazyMean(ent_coef_losses))
