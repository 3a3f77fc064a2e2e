"""Several SAC runs trained in one process, in lockstep, with their networks stacked.

N independent SB3 SAC runs (each its own environment, replay buffer, optimizers, entropy
coefficient, seed and learning curve) take one environment step each and then one gradient step
each, together: every layer of the N actors (and of the 2 x N critics and their targets) is one
batched matrix product (``torch.baddbmm`` over weights stacked to ``(N, out, in)``), so the
per-operation overhead that dominates a 64-sample SAC update is paid once for N runs.

The update is SB3 2.2.1's SAC (Haarnoja et al. 2018, the paper's expert algorithm, Appendix A),
computed as :class:`~capctl.agents.lean_sac.LeanSAC` computes it, run by run:

* each run's losses are its own batch means; the sum over runs is back-propagated, which gives
  every run exactly its own gradient (the runs share no parameter);
* Adam is PyTorch's fused Adam applied to each run's slices with that run's learning rate (the
  linear 1e-3 -> 1e-4 schedule of its own budget), or, for models whose optimizers are SB3's own
  per-tensor Adam (``lockstep-sb3adam`` learners), that Adam (:class:`~capctl.agents.lean_adam.StackedAdam`);
* every random draw a single run takes (its policy's action noise, the replay-buffer indices,
  the actor's reparameterisation noise) comes from that run's own generators, in the single
  run's order, so a run trained in lockstep draws what it would have drawn alone.

The SB3 models stay the record of each run: :meth:`LockstepSAC.sync` copies the stacked
parameters and optimizer moments back into them (at checkpoints and at the end), so checkpoints,
final models and replay buffers are ordinary SB3 SAC files that ``SAC.load`` reads and the single
trainers resume.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn

from capctl.agents.experts import HookDispatcher, TrainHooks
from capctl.agents.lean_adam import StackedAdam, per_tensor_adam
from capctl.agents.lean_sac import denormals_flushed

__all__ = ["LockstepSAC", "RunRNG", "capture_rng", "compatible"]

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
_SQUASH_EPS = 1e-6


@dataclass
class RunRNG:
    """One run's private random streams: torch (action and actor noise) and numpy (batch indices)."""

    torch: th.Generator
    numpy: np.random.RandomState

    @classmethod
    def from_seed(cls, seed: int) -> RunRNG:
        g = th.Generator()
        g.manual_seed(seed)
        return cls(g, np.random.RandomState(seed))

    @classmethod
    def for_resumed(cls, model: SAC) -> RunRNG:
        """Streams for a model that did not just come from its constructor (a resumed checkpoint):
        derived from its seed and step count, so a resume is reproducible."""
        return cls.from_seed(int(model.seed or 0) * 1_000_003 + int(model.num_timesteps))


def capture_rng() -> RunRNG:
    """The process's global torch and numpy streams as they are now, as a private copy.

    Called right after building a model, it gives the streams a single run of that model would
    go on drawing from (SB3 seeds the global generators when it builds a model).
    """
    g = th.Generator()
    g.set_state(th.get_rng_state())
    rs = np.random.RandomState()
    rs.set_state(np.random.get_state())
    return RunRNG(g, rs)


def _mlp_layers(seq: nn.Sequential) -> list[nn.Linear]:
    """The Linear layers of a Linear/ReLU stack (the only shape the lockstep path takes)."""
    layers = []
    for i, layer in enumerate(seq):
        if isinstance(layer, nn.Linear):
            layers.append(layer)
        elif not isinstance(layer, nn.ReLU):
            raise ValueError(f"lockstep supports Linear/ReLU MLPs only, found {type(layer).__name__}")
        if isinstance(layer, nn.Linear) and i + 1 < len(seq) and not isinstance(seq[i + 1], nn.ReLU):
            raise ValueError("lockstep supports Linear/ReLU MLPs only")
    return layers


def _shape_key(model: SAC) -> tuple:
    a, c = model.actor, model.critic
    return (
        tuple(tuple(layer.weight.shape) for layer in _mlp_layers(a.latent_pi)),
        tuple(a.mu.weight.shape), tuple(a.log_std.weight.shape),
        tuple(tuple(tuple(layer.weight.shape) for layer in _mlp_layers(q)) for q in c.q_networks),
        model.batch_size, model.learning_starts, model.target_update_interval,
        model.gradient_steps, model.train_freq.frequency, model.train_freq.unit.value,
        float(model.target_entropy),
        tuple(np.ravel(model.action_space.low)), tuple(np.ravel(model.action_space.high)),
    )


def compatible(models: Sequence[SAC]) -> None:
    """Raise ``ValueError`` unless the models can train in lockstep (same shapes and update rule)."""
    for m in models:
        if not isinstance(m, SAC):
            raise ValueError("lockstep trains SAC models only")
        if m.use_sde or m.action_noise is not None or m.ent_coef_optimizer is None:
            raise ValueError("lockstep needs SAC without gSDE or action noise, with the tuned entropy coefficient")
        if not (isinstance(m.actor.features_extractor, FlattenExtractor)
                and isinstance(m.critic.features_extractor, FlattenExtractor)):
            raise ValueError("lockstep needs SB3's flat MLP policy")
        if m.gradient_steps != 1 or m.train_freq.frequency != 1 or m.train_freq.unit.value != "step":
            raise ValueError("lockstep implements train_freq = 1 step, gradient_steps = 1 (the paper's SAC)")
        if m.n_envs != 1 or m.critic.n_critics != 2 or m.target_update_interval != 1:
            raise ValueError("lockstep needs one env per run, twin critics, target update every step")
        if _storage(m) is None:
            raise ValueError("lockstep does not support VecNormalize or memory-optimised replay buffers")
    keys = {_shape_key(m) for m in models}
    if len(keys) > 1:
        raise ValueError("lockstep runs must share network shapes, batch size, learning_starts and action space")


def _storage(model: SAC) -> ReplayBuffer | None:
    """The plain replay buffer a run's batches are gathered from (LeanSAC's ``batch_storage``: a GAIL
    learner's generator keeps its transitions in the buffer its relabeling wrapper holds)."""
    own = getattr(model, "batch_storage", None)
    if own is not None:
        return own()
    buf = model.replay_buffer
    ok = type(buf) is ReplayBuffer and not buf.optimize_memory_usage and model._vec_normalize_env is None
    return buf if ok else None


def _stored(t: th.Tensor) -> th.Tensor:
    """A model tensor in the stacks' layout: weights transposed to (in, out), biases as they are."""
    return t.t() if t.dim() == 2 else t


def _model_layout(t: th.Tensor) -> th.Tensor:
    """A run's slice of a stacked tensor, back in the model's layout (a contiguous copy)."""
    return (t.t() if t.dim() == 2 else t).clone(memory_format=th.contiguous_format)


class _Stack:
    """The parameters of one kind of network of all N runs, stacked: per layer the weights as
    (N, in, out) (transposed: ``baddbmm`` over contiguous right-hand sides measured ~20 % faster,
    forward and backward, than over transposed views) and the biases as (N, out)."""

    def __init__(self, modules_per_run: Sequence[Sequence[nn.Linear]], requires_grad: bool) -> None:
        n_layers = len(modules_per_run[0])
        self.w = [th.stack([_stored(m[k].weight.detach()) for m in modules_per_run]).contiguous()
                  .requires_grad_(requires_grad) for k in range(n_layers)]
        self.b = [th.stack([m[k].bias.detach() for m in modules_per_run]).contiguous().requires_grad_(requires_grad)
                  for k in range(n_layers)]

    def select(self, runs: th.Tensor) -> _Stack:
        """The stack of some of the runs (copies; for a forward pass without gradients)."""
        sub = _Stack.__new__(_Stack)
        sub.w = [w[runs] for w in self.w]
        sub.b = [b[runs] for b in self.b]
        return sub

    def tensors(self) -> list[th.Tensor]:
        """Weight, bias of each layer in turn (the order of SB3's ``parameters()``)."""
        return [t for pair in zip(self.w, self.b) for t in pair]

    def forward(self, x: th.Tensor, start: int = 0, stop: int | None = None, relu_last: bool = True,
                detach: bool = False) -> th.Tensor:
        ws, bs = self.w[start:stop], self.b[start:stop]
        for k, (w, b) in enumerate(zip(ws, bs)):
            if detach:
                w, b = w.detach(), b.detach()
            x = th.baddbmm(b.unsqueeze(1), x, w)
            if relu_last or k + 1 < len(ws):
                x = x.relu_()  # in place: baddbmm's backward needs its inputs, not its output
        return x


def _opt_moments(opt: th.optim.Optimizer, params: Sequence[th.Tensor]) -> tuple[list[tuple], float]:
    """Adam's (exp_avg, exp_avg_sq) per parameter and its step count (zeros before the first step)."""
    out, step = [], 0.0
    for p in params:
        s = opt.state.get(p, {})
        if "exp_avg" in s:
            out.append((s["exp_avg"].detach(), s["exp_avg_sq"].detach()))
            step = float(s["step"])
        else:
            out.append((th.zeros_like(p), th.zeros_like(p)))
    return out, step


@dataclass
class _RunView:
    """What one run keeps beside the stacks: its model, generators, hooks and last losses (the stacked
    losses of its last gradient step, row ``i`` its own: read only when logged)."""

    model: SAC
    rng: RunRNG
    total: int
    hooks: HookDispatcher | None = None
    losses: dict[str, th.Tensor] = field(default_factory=dict)

    def last_losses(self, i: int) -> dict[str, th.Tensor]:
        return {k: v[i] for k, v in self.losses.items()}


class LockstepSAC:
    """Train N SB3 SAC models in lockstep (see the module docstring).

    ``models`` are built as for single runs (same seeds, same hyperparameters); ``rngs[i]`` is run
    i's private streams (:func:`capture_rng` right after building it gives a fresh run the draws it
    would take alone; None: :meth:`RunRNG.for_resumed`); ``totals[i]`` its budget in env steps; ``hooks[i]`` its
    :class:`~capctl.agents.experts.TrainHooks`, called as a single run's are (its model synced before
    each checkpoint and each validation).
    """

    def __init__(self, models: Sequence[SAC], totals: Sequence[int], rngs: Sequence[RunRNG] | None = None,
                 hooks: Sequence[TrainHooks | None] | None = None) -> None:
        compatible(models)
        if len(models) != len(totals):
            raise ValueError("one budget per model")
        rngs = list(rngs) if rngs is not None else [None] * len(models)
        rngs = [g if g is not None else RunRNG.for_resumed(m) for g, m in zip(rngs, models)]
        hooks = list(hooks) if hooks is not None else [None] * len(models)
        self.runs = [_RunView(m, r, int(t), HookDispatcher(h) if h is not None else None)
                     for m, r, t, h in zip(models, rngs, totals, hooks)]
        self._stack()
        self._batch_buffers()

    # -- stacking ------------------------------------------------------------------------------
    @property
    def models(self) -> list[SAC]:
        return [r.model for r in self.runs]

    def _stack(self) -> None:
        ms = self.models
        self.per_tensor = per_tensor_adam(ms)
        self.actor = _Stack([[*_mlp_layers(m.actor.latent_pi), m.actor.mu, m.actor.log_std] for m in ms], True)
        self.n_latent = len(_mlp_layers(ms[0].actor.latent_pi))
        self.critic = [_Stack([_mlp_layers(m.critic.q_networks[q]) for m in ms], True) for q in range(2)]
        self.target = [_Stack([_mlp_layers(m.critic_target.q_networks[q]) for m in ms], False) for q in range(2)]
        self.log_alpha = th.stack([m.log_ent_coef.detach().reshape(()) for m in ms]).requires_grad_(True)
        self.target_entropy = float(ms[0].target_entropy)
        self._gamma = th.tensor([float(m.gamma) for m in ms]).reshape(-1, 1, 1)  # each run's own discount
        self._tau = [float(m.tau) for m in ms]

        def adam(get_opt, stack_tensors, model_params) -> StackedAdam:
            per_run = [_opt_moments(get_opt(m), model_params(m)) for m in ms]
            moments = [(th.stack([_stored(pr[0][k][0]) for pr in per_run]).contiguous(),
                        th.stack([_stored(pr[0][k][1]) for pr in per_run]).contiguous())
                       for k in range(len(stack_tensors))]
            opt = get_opt(ms[0])
            g = opt.param_groups[0]
            return StackedAdam(stack_tensors, moments, [pr[1] for pr in per_run], tuple(g["betas"]), g["eps"],
                               per_tensor=self.per_tensor, weight_decay=g["weight_decay"])

        self._actor_params = lambda m: [*self._linear_params([*_mlp_layers(m.actor.latent_pi), m.actor.mu,
                                                              m.actor.log_std])]
        self._critic_params = lambda m: [p for q in m.critic.q_networks for p in self._linear_params(_mlp_layers(q))]
        self.actor_opt = adam(lambda m: m.actor.optimizer, self.actor.tensors(), self._actor_params)
        self.critic_opt = adam(lambda m: m.critic.optimizer, [t for c in self.critic for t in c.tensors()],
                               self._critic_params)
        ent = [_opt_moments(m.ent_coef_optimizer, [m.log_ent_coef]) for m in ms]
        g = ms[0].ent_coef_optimizer.param_groups[0]
        self.ent_opt = StackedAdam([self.log_alpha],
                                   [(th.stack([e[0][0][0].reshape(()) for e in ent]),
                                     th.stack([e[0][0][1].reshape(()) for e in ent]))],
                                   [e[1] for e in ent], tuple(g["betas"]), g["eps"], per_tensor=self.per_tensor,
                                   weight_decay=g["weight_decay"])
        self._targets = [t for c in self.target for t in c.tensors()]
        self._critic_tensors = [t.data for c in self.critic for t in c.tensors()]

    @staticmethod
    def _linear_params(layers: Sequence[nn.Linear]) -> list[th.Tensor]:
        return [p for layer in layers for p in (layer.weight, layer.bias)]

    def sync(self, runs: Sequence[int] | None = None) -> None:
        """Copy the stacked parameters, targets, Adam moments and entropy coefficient into the models."""
        for i in range(len(self.runs)) if runs is None else runs:
            m = self.runs[i].model
            with th.no_grad():
                for p, t in zip(self._actor_params(m), self.actor.tensors()):
                    p.copy_(_model_layout(t[i]))
                for p, t in zip(self._critic_params(m), self._critic_tensors):
                    p.copy_(_model_layout(t[i]))
                target_params = [p for q in m.critic_target.q_networks for p in self._linear_params(_mlp_layers(q))]
                for p, t in zip(target_params, self._targets):
                    p.copy_(_model_layout(t[i]))
                m.log_ent_coef.copy_(self.log_alpha[i].reshape(m.log_ent_coef.shape))
            lr = getattr(self, "_lrs", None)
            if lr is not None:
                for opt in (m.actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer):
                    for group in opt.param_groups:  # what SB3's _update_learning_rate leaves there
                        group["lr"] = lr[i]
            for opt, params, adam in ((m.actor.optimizer, self._actor_params(m), self.actor_opt),
                                      (m.critic.optimizer, self._critic_params(m), self.critic_opt),
                                      (m.ent_coef_optimizer, [m.log_ent_coef], self.ent_opt)):
                if adam.steps[i] == 0:
                    continue
                for p, mom, sq in zip(params, adam.exp_avg, adam.exp_avg_sq):
                    opt.state[p] = {"step": th.tensor(adam.steps[i]),
                                    "exp_avg": _model_layout(mom[i]).reshape(p.shape),
                                    "exp_avg_sq": _model_layout(sq[i]).reshape(p.shape)}

    # -- the two halves of a step --------------------------------------------------------------
    def _actor(self, obs: th.Tensor, noise: th.Tensor, actor: _Stack | None = None) -> tuple[th.Tensor, th.Tensor]:
        """LeanSAC's ``_actor_log_prob`` for all runs (or those of ``actor``, a :meth:`_Stack.select`):
        (N, B, obs) -> actions (N, B, A), log-prob (N, B)."""
        actor = self.actor if actor is None else actor
        latent = actor.forward(obs, 0, self.n_latent, relu_last=True)
        mean = actor.forward(latent, self.n_latent, self.n_latent + 1, relu_last=False)
        log_std = th.clamp(actor.forward(latent, self.n_latent + 1, None, relu_last=False), LOG_STD_MIN, LOG_STD_MAX)
        scale = log_std.exp()
        gauss = mean + noise * scale
        actions = th.tanh(gauss)
        log_prob = (-((gauss - mean) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI).sum(dim=-1)
        log_prob = log_prob - th.sum(th.log(1 - actions**2 + _SQUASH_EPS), dim=-1)
        return actions, log_prob

    @staticmethod
    def _qs(stacks: Sequence[_Stack], obs: th.Tensor, actions: th.Tensor, detach: bool = False) -> list[th.Tensor]:
        x = th.cat([obs, actions], dim=-1)
        return [s.forward(x, relu_last=False, detach=detach) for s in stacks]

    def _act(self, active: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each active run's (env action, buffer action), as SB3's ``_sample_action`` gives them."""
        out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        policy_runs = []
        for i in active:
            m = self.runs[i].model
            if m.num_timesteps < m.learning_starts:
                out[i] = m._sample_action(m.learning_starts, None, 1)  # the action space's own stream
            else:
                policy_runs.append(i)
        if policy_runs:
            sel = th.as_tensor(policy_runs)
            obs = th.as_tensor(np.stack([np.asarray(self.runs[i].model._last_obs, dtype=np.float32)
                                         for i in policy_runs]))
            a_dim = self.runs[policy_runs[0]].model.action_space.shape[0]
            noise = th.stack([th.empty((1, a_dim)).normal_(generator=self.runs[i].rng.torch) for i in policy_runs])
            with th.no_grad():
                actor = None if len(policy_runs) == len(self.runs) else self.actor.select(sel)
                actions, _ = self._actor(obs, noise, actor)
            actions = actions.numpy()
            pol = self.runs[policy_runs[0]].model.policy  # one action space (compatible()); SB3's
            buffer_actions = pol.scale_action(pol.unscale_action(actions.reshape(len(policy_runs), -1)))
            env_actions = pol.unscale_action(buffer_actions)  # rescalings are elementwise: all rows at once
            for k, i in enumerate(policy_runs):
                out[i] = (env_actions[k:k + 1], buffer_actions[k:k + 1])
        return [out[i] for i in active]

    def _sample(self, i: int) -> None:
        """Run i's replay batch into row i of the stacked batch: SB3's ``ReplayBuffer.sample`` (the same
        two index draws, from the run's own numpy stream) without its per-array tensor copies."""
        r = self.runs[i]
        buf = _storage(r.model)
        rs = r.rng.numpy
        upper = buf.buffer_size if buf.full else buf.pos
        bi = rs.randint(0, upper, size=self._b)
        ei = rs.randint(0, high=buf.n_envs, size=(self._b,))
        self._np_obs[i] = buf.observations[bi, ei, :]
        self._np_act[i] = buf.actions[bi, ei, :]
        self._np_next[i] = buf.next_observations[bi, ei, :]
        self._np_done[i, :, 0] = buf.dones[bi, ei] * (1 - buf.timeouts[bi, ei])
        relabel = getattr(r.model, "batch_rewards", None)
        if relabel is None:
            self._np_rew[i, :, 0] = buf.rewards[bi, ei]
        else:  # LeanSAC's hook: a GAIL generator's rewards from its discriminator of now
            self._np_rew[i] = relabel(self._np_obs[i], self._np_act[i], self._np_next[i], self._np_done[i],
                                      buf.rewards[bi, ei].reshape(-1, 1))

    def _batch_buffers(self) -> None:
        n, b = len(self.runs), self.runs[0].model.batch_size
        m = self.runs[0].model
        self._b = b
        od, ad = m.replay_buffer.obs_shape[0], m.replay_buffer.action_dim
        self._np_obs = np.zeros((n, b, od), np.float32)
        self._np_next = np.zeros((n, b, od), np.float32)
        self._np_act = np.zeros((n, b, ad), np.float32)
        self._np_done = np.zeros((n, b, 1), np.float32)
        self._np_rew = np.zeros((n, b, 1), np.float32)
        self._noise1 = th.zeros((n, b, ad))
        self._noise2 = th.zeros((n, b, ad))

    def _train(self, runs: list[int]) -> None:
        """One gradient step for each run in ``runs`` (the others' parameters do not move)."""
        n = len(self.runs)
        for i in runs:
            self._sample(i)
            g = self.runs[i].rng.torch
            self._noise1[i].normal_(generator=g)  # the draws of the single run's two actor passes
            self._noise2[i].normal_(generator=g)
        obs, next_obs = th.from_numpy(self._np_obs), th.from_numpy(self._np_next)
        acts, rewards, dones = th.from_numpy(self._np_act), th.from_numpy(self._np_rew), th.from_numpy(self._np_done)
        noise1, noise2 = self._noise1, self._noise2
        everyone = len(runs) == n
        mask = None if everyone else th.tensor([1.0 if i in runs else 0.0 for i in range(n)])

        def total(per_run: th.Tensor) -> th.Tensor:
            return per_run.sum() if mask is None else (per_run * mask).sum()

        lrs = [r.model.lr_schedule(r.model._current_progress_remaining) for r in self.runs]
        self._lrs = lrs
        for i in runs:
            self.runs[i].model._n_updates += 1
        gamma = self._gamma

        actions_pi, log_prob = self._actor(obs, noise1)
        log_prob = log_prob.unsqueeze(-1)  # (N, B, 1)
        # entropy coefficient: each run's loss is its batch mean; the sum gives each its own gradient
        ent_coef = th.exp(self.log_alpha.detach()).reshape(n, 1, 1)
        ent_loss_runs = -(self.log_alpha.reshape(n, 1, 1) * (log_prob + self.target_entropy).detach()).mean(dim=(1, 2))
        self.ent_opt.zero_grad()
        total(ent_loss_runs).backward()
        self.ent_opt.step(lrs, runs)

        with th.no_grad():
            next_actions, next_log_prob = self._actor(next_obs, noise2)
            next_q = th.min(th.cat(self._qs(self.target, next_obs, next_actions), dim=-1), dim=-1, keepdim=True)[0]
            next_q = next_q - ent_coef * next_log_prob.unsqueeze(-1)
            target_q = rewards + (1 - dones) * gamma * next_q
        current_q = self._qs(self.critic, obs, acts)
        critic_loss_runs = 0.5 * sum(((q - target_q) ** 2).mean(dim=(1, 2)) for q in current_q)
        self.critic_opt.zero_grad()
        total(critic_loss_runs).backward()
        self.critic_opt.step(lrs, runs)

        q_pi = th.cat(self._qs(self.critic, obs, actions_pi, detach=True), dim=-1)
        min_q_pi = th.min(q_pi, dim=-1, keepdim=True)[0]
        actor_loss_runs = (ent_coef * log_prob - min_q_pi).mean(dim=(1, 2))
        self.actor_opt.zero_grad()
        total(actor_loss_runs).backward()
        self.actor_opt.step(lrs, runs)

        with th.no_grad():  # Polyak: t <- t (1 - tau) + tau p, for the stepped runs only (each its own tau)
            if everyone and len(set(self._tau)) == 1:
                th._foreach_mul_(self._targets, 1 - self._tau[0])
                th._foreach_add_(self._targets, self._critic_tensors, alpha=self._tau[0])
            else:
                for i in runs:
                    ts = [t[i] for t in self._targets]
                    th._foreach_mul_(ts, 1 - self._tau[i])
                    th._foreach_add_(ts, [c[i] for c in self._critic_tensors], alpha=self._tau[i])
        losses = {"train/actor_loss": actor_loss_runs.detach(), "train/critic_loss": critic_loss_runs.detach(),
                  "train/ent_coef": ent_coef.detach().reshape(n), "train/ent_coef_loss": ent_loss_runs.detach()}
        for i in runs:
            self.runs[i].losses = losses

    # -- the loop ------------------------------------------------------------------------------
    def step(self, active: Sequence[int]) -> list[list[dict]]:
        """One environment step of each run in ``active`` (set up to learn: SB3's ``_setup_learn``),
        then one gradient step of each of them past its ``learning_starts``, as SB3's
        ``collect_rollouts`` and ``train`` take them; each run's step infos."""
        steps = self._act(list(active))
        train_runs, out = [], []
        for i, (action, buffer_action) in zip(active, steps):
            r = self.runs[i]
            m = r.model
            new_obs, rewards, dones, infos = m.env.step(action)
            m.num_timesteps += 1
            if r.hooks is not None:
                r.hooks.step(m, m.num_timesteps, infos, lambda r=r, i=i: r.last_losses(i),
                             sync_weights=lambda i=i: self.sync([i]))
            m._update_info_buffer(infos, dones)
            m._store_transition(m.replay_buffer, buffer_action, new_obs, rewards, dones, infos)
            m._update_current_progress_remaining(m.num_timesteps, m._total_timesteps)
            m._on_step()
            m._episode_num += int(np.sum(dones))
            if m.num_timesteps > 0 and m.num_timesteps > m.learning_starts:
                train_runs.append(i)
            out.append(infos)
        if train_runs:
            with denormals_flushed():  # as LeanSAC's update (capctl.agents.lean_sac)
                self._train(train_runs)
        return out

    def learn(self, on_progress: Callable[[int], None] | None = None) -> list[SAC]:
        """Train every run to its budget; the models hold the result (synced) when this returns."""
        for r in self.runs:
            m = r.model
            remaining = r.total - m.num_timesteps
            if remaining > 0:
                m._setup_learn(remaining, None, reset_num_timesteps=m.num_timesteps == 0, tb_log_name="lockstep",
                               progress_bar=False)
        active = [i for i, r in enumerate(self.runs) if r.model.num_timesteps < r.total]
        t_progress = 0.0
        while active:
            self.step(active)
            if on_progress is not None and time.monotonic() - t_progress > 0.2:
                t_progress = time.monotonic()
                on_progress(sum(r.model.num_timesteps for r in self.runs))
            done = [i for i in active if self.runs[i].model.num_timesteps >= self.runs[i].total]
            if done:
                self.sync(done)
                active = [i for i in active if i not in done]
        self.sync()
        return self.models
