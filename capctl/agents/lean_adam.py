"""Adam and Polyak updates with less overhead per step, shared by the lean trainers.

:class:`_LeanAdam` runs a single-group torch Adam's ``zero_grad`` and ``step`` without the
``Optimizer`` wrapper: PyTorch's fused CPU kernel (LeanSAC's default), or SB3's own per-tensor
Adam laid out on flat buffers (:class:`_Flat`: ``lean-sb3adam`` learners, LeanDDPG), bit for bit
the per-tensor update. :func:`flat_targets` lays Polyak targets out as their parameters' flat
buffer, so the target update is two operations. :class:`StackedAdam` is either Adam over N runs'
stacked parameters. Used by :mod:`capctl.agents.lean_sac`, :mod:`capctl.agents.lean_ddpg` and
:mod:`capctl.agents.lockstep`.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch as th
from torch.optim.adam import adam as functional_adam

if TYPE_CHECKING:
    from stable_baselines3 import SAC

__all__ = ["StackedAdam", "flat_targets", "fused_adam_", "per_tensor_adam", "single_tensor_adam_"]


def fused_adam_(params: list[th.Tensor], grads: list[th.Tensor], exp_avgs: list[th.Tensor],
                exp_avg_sqs: list[th.Tensor], steps: list[th.Tensor], *, lr: float, betas: tuple[float, float],
                eps: float, weight_decay: float = 0.0) -> None:
    """PyTorch's fused CPU Adam kernel (what ``Adam(fused=True).step`` calls), in place; ``steps``
    are the step counts the update uses (the kernel reads them, the caller advances them)."""
    th._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=lr, beta1=betas[0],
                    beta2=betas[1], weight_decay=weight_decay, eps=eps, maximize=False, grad_scale=None,
                    found_inf=None)


def single_tensor_adam_(p: th.Tensor, g: th.Tensor, m: th.Tensor, v: th.Tensor, *, lr: float, beta1: float,
                        beta2: float, eps: float, weight_decay: float, step: float,
                        out: th.Tensor | None = None) -> None:
    """``torch.optim.adam._single_tensor_adam``'s update of one tensor at step ``step`` (no amsgrad,
    maximize, capturable or differentiable: SB3's Adam on the CPU), in place: each element goes
    through its operations (``lerp_``, ``mul_``/``addcmul_``, ``sqrt``, ``div``, ``add_``,
    ``addcdiv_``, each element-wise, and each computing an element the same way in its kernel's
    vectorised body and its scalar tail; torch's own ``sqrt``, which is not correctly rounded on every
    CPU, so no other ``sqrt`` would do) with its scalars, whatever tensor holds it: one parameter, a
    flat buffer of several (:class:`_Flat`), N runs' stacked slices (:class:`StackedAdam`).
    ``out``: a buffer for the denominator (else a new tensor)."""
    if weight_decay != 0:
        g = g.add(p, alpha=weight_decay)
    m.lerp_(g, 1 - beta1)
    v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
    bias_correction1 = 1 - beta1**step
    bias_correction2 = 1 - beta2**step
    step_size = lr / bias_correction1
    bias_correction2_sqrt = bias_correction2**0.5
    denom = th.sqrt(v, out=out).div_(bias_correction2_sqrt).add_(eps)  # (v.sqrt() / c).add_(eps)
    p.addcdiv_(m, denom, value=-step_size)


def _flat_views(tensors: list[th.Tensor]) -> tuple[th.Tensor, list[th.Tensor]]:
    """One new 1-D buffer holding the values of ``tensors`` in order, and views of it shaped as each."""
    with th.no_grad():
        buf = th.cat([t.detach().reshape(-1) for t in tensors])
    return buf, [v.view_as(t) for v, t in zip(buf.split([t.numel() for t in tensors]), tensors, strict=True)]


class _Flat:
    """One optimizer's parameters, Adam moments and step counts as views of one buffer each (SB3's
    per-tensor Adam, ``lean-sb3adam``): the per-tensor update's element-wise operations then run once
    over each buffer instead of once per tensor (12 tensors in the paper's SAC critics, 8 in its actor:
    ~1.5 ms of a ~5 ms learner step on one core went to their Python and dispatch overhead).

    Each element goes through the same operations with the same scalars as in
    ``torch.optim.adam._single_tensor_adam`` (:func:`single_tensor_adam_` on the buffers), so the
    result is the per-tensor update's bit for bit: ``tests/test_gail_trainers.py`` checks it against
    SB3's learner, on whatever CPU runs the suite. The parameters stay the same ``nn.Parameter``
    objects (their ``.data`` becomes a view), the optimizer's state keeps one ``exp_avg`` /
    ``exp_avg_sq`` / ``step`` per parameter (the views), so ``state_dict``, saving and loading are
    SB3's. Checked before each use (:meth:`valid`): a loaded optimizer state or anything else that
    replaced a tensor is flattened afresh."""

    __slots__ = ("params", "p", "m", "v", "t", "g", "d", "pviews", "mviews", "vviews", "steps", "__weakref__")

    def __init__(self, opt: th.optim.Optimizer, params: list[th.Tensor]) -> None:
        st = [opt.state[p] for p in params]
        self.p, self.pviews = _flat_views(params)
        self.m, self.mviews = _flat_views([s["exp_avg"] for s in st])
        self.v, self.vviews = _flat_views([s["exp_avg_sq"] for s in st])
        self.t, self.steps = _flat_views([s["step"] for s in st])  # the step counts (0-dim float tensors)
        # the gradients and the denominator, written in place each step (a fresh ~0.5 MB tensor per
        # operation costs its page faults: the fused kernel allocates nothing)
        self.g, self.d = th.empty_like(self.p), th.empty_like(self.p)
        self.params = params
        for p, pv, s, mv, vv, t in zip(params, self.pviews, st, self.mviews, self.vviews, self.steps, strict=True):
            p.data = pv
            s["exp_avg"], s["exp_avg_sq"], s["step"] = mv, vv, t

    @staticmethod
    def eligible(opt: th.optim.Optimizer, params: list[th.Tensor]) -> bool:
        """Dense float parameters of one dtype and device, real, contiguous, with Adam's state and
        one step count (a fallback ``Optimizer.step`` that skipped a parameter leaves them unequal).
        One parameter too (the entropy coefficient's): the functional's per-call work is most of its
        update."""
        if not params:
            return False
        p0 = params[0]
        if not all(p.dtype == p0.dtype and p.device == p0.device and p.layout == th.strided and p.is_contiguous()
                   and p.is_floating_point() for p in params):
            return False
        st = [opt.state.get(p) for p in params]
        if not all(s and "exp_avg" in s and s["exp_avg"].is_contiguous() and s["exp_avg_sq"].is_contiguous()
                   and s["step"].dim() == 0 and s["step"].dtype == st[0]["step"].dtype for s in st):
            return False
        return len({float(s["step"]) for s in st}) == 1

    def valid(self, opt: th.optim.Optimizer, params: list[th.Tensor]) -> bool:
        """The same parameters, still on these buffers, with these moment tensors as their state."""
        if len(params) != len(self.params) or any(a is not b for a, b in zip(params, self.params, strict=True)):
            return False
        for p, pv, mv, vv, t in zip(params, self.pviews, self.mviews, self.vviews, self.steps, strict=True):
            s = opt.state.get(p)
            if (s is None or s.get("exp_avg") is not mv or s.get("exp_avg_sq") is not vv or s.get("step") is not t
                    or p.data_ptr() != pv.data_ptr()):
                return False
        return True

    def step(self, grads: list[th.Tensor], *, lr: float, beta1: float, beta2: float, eps: float,
             weight_decay: float) -> None:
        """``_single_tensor_adam`` (no amsgrad, maximize, capturable or differentiable) on the buffers."""
        self.t.add_(1)  # each parameter's ``step_t += 1``
        g = th.cat([x.reshape(-1) for x in grads], out=self.g)
        single_tensor_adam_(self.p, g, self.m, self.v, lr=lr, beta1=beta1, beta2=beta2, eps=eps,
                            weight_decay=weight_decay, step=self.t[0].item(), out=self.d)


def flat_targets(cache: tuple | None, flat: _Flat | None, params: list[th.Tensor],
                 targets: list[th.Tensor]) -> tuple[th.Tensor | None, tuple | None]:
    """Polyak targets' values as one buffer laid out as the flat Adam buffer of their parameters
    (``lean-sb3adam``: :class:`_Flat`), their tensors views of it, so that the Polyak update is two
    operations on two buffers: (the buffer, the cache to pass next time); (None, cache) where the
    optimizer is not flat or does not hold exactly ``params``. Each element is updated as SB3's
    ``polyak_update`` updates it. ``cache`` is what the previous call returned (None at first)."""
    if flat is None:
        return None, cache
    if cache is not None and cache[0] is flat and cache[1] is params and all(  # laid out for these already
            t.data_ptr() == v.data_ptr() for t, v in zip(targets, cache[3], strict=True)):
        return cache[2], cache
    if len(flat.params) != len(params) or any(a is not b for a, b in zip(flat.params, params, strict=True)):
        return None, cache
    if len(targets) != len(params) or any(t.shape != p.shape or t.dtype != p.dtype or t.device != p.device
                                          or not t.is_contiguous() for t, p in zip(targets, params, strict=True)):
        return None, cache
    buf, views = _flat_views(targets)
    for t, v in zip(targets, views, strict=True):
        t.data = v
    return buf, (flat, params, buf, views)


#: each optimizer's flat buffers (``_Flat``), kept while the optimizer lives
_FLAT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class _LeanAdam:
    """``zero_grad`` and ``step`` of a single-group torch Adam without the ``Optimizer`` wrapper's
    per-call work (``Adam.step``'s group building and checks, ``zero_grad``'s loop: ~0.5 ms of a 4.6
    ms profiled update on one core), on the optimizer's own state tensors:

    * fused (``fused=True``, LeanSAC's): the kernel ``torch.optim.adam._fused_adam`` calls, with its
      step counters advanced as it advances them;
    * SB3's per-tensor Adam (``fused`` unset or False, ``lean-sb3adam``): its operations run over the
      parameters and moments laid out in flat buffers (:class:`_Flat`), bit for bit the per-tensor
      update; where they cannot be (``foreach`` set, mixed dtypes, ...), torch's public functional
      ``torch.optim.adam.adam``, the very function ``Adam.step`` calls, with the same arguments
      (``foreach`` and ``fused`` as the group has them, so torch picks the same kernel). Either way
      the update is SB3's bit for bit (``tests/test_gail_trainers.py``).

    The first step (which creates the state), a gradient missing, or any other option (amsgrad,
    hooks, several groups, ...) goes through ``opt.step()`` itself. Made afresh at each ``train``
    call, so a loaded optimizer state is always the one updated."""

    def __init__(self, opt: th.optim.Optimizer) -> None:
        self.opt = opt
        self.group = opt.param_groups[0]
        self.params: list[th.Tensor] = list(self.group["params"])
        g = self.group
        self.plain = (len(opt.param_groups) == 1 and not g.get("amsgrad") and not g.get("maximize")
                      and not g.get("capturable") and not g.get("differentiable")
                      and not g.get("decoupled_weight_decay") and not opt._optimizer_step_pre_hooks
                      and not opt._optimizer_step_post_hooks)
        self.fused = g.get("fused") is True  # else SB3's per-tensor Adam, through the functional
        self.state: tuple[list, list, list] | None = None
        self.flat: _Flat | None = None
        self._bind()

    def _bind(self) -> None:
        """The optimizer's state tensors, once it has them (after its first step); for SB3's Adam,
        laid out flat where they can be."""
        opt = self.opt
        if self.plain and all(p in opt.state and "exp_avg" in opt.state[p] for p in self.params):
            if not self.fused and not self.group.get("foreach") and not self.group.get("fused"):
                flat = _FLAT.get(opt)
                if flat is None or not flat.valid(opt, self.params):
                    flat = _Flat(opt, self.params) if _Flat.eligible(opt, self.params) else None
                    if flat is None:
                        _FLAT.pop(opt, None)
                    else:
                        _FLAT[opt] = flat
                self.flat = flat
            st = [opt.state[p] for p in self.params]
            self.state = ([s["exp_avg"] for s in st], [s["exp_avg_sq"] for s in st], [s["step"] for s in st])

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def step(self) -> None:
        grads = [p.grad for p in self.params]
        if self.state is None or any(g is None for g in grads):
            self.opt.step()
            _FLAT.pop(self.opt, None)  # it may have advanced some step counts only
            self.flat = None
            self._bind()  # the state exists now
            return
        g = self.group
        exp_avgs, exp_avg_sqs, steps = self.state
        if self.fused:
            th._foreach_add_(steps, 1)
            fused_adam_(self.params, grads, exp_avgs, exp_avg_sqs, steps, lr=g["lr"], betas=g["betas"], eps=g["eps"],
                        weight_decay=g["weight_decay"])
            return
        beta1, beta2 = g["betas"]
        with th.no_grad():  # as Adam.step runs it (not differentiable); the function advances the steps
            if self.flat is not None:
                self.flat.step(grads, lr=float(g["lr"]), beta1=float(beta1), beta2=float(beta2), eps=g["eps"],
                               weight_decay=g["weight_decay"])
                return
            functional_adam(self.params, grads, exp_avgs, exp_avg_sqs, [], steps, foreach=g["foreach"],
                            capturable=False, differentiable=False, fused=g["fused"], grad_scale=None, found_inf=None,
                            has_complex=False, decoupled_weight_decay=False, amsgrad=False, beta1=beta1, beta2=beta2,
                            lr=g["lr"], weight_decay=g["weight_decay"], eps=g["eps"], maximize=False)


def per_tensor_adam(models: Sequence[SAC]) -> bool:
    """Whether the models' optimizers are SB3's per-tensor Adam (``fused`` unset or False: a
    ``lean-sb3adam`` learner's) rather than the fused kernel (LeanSAC's); all alike, or ValueError."""
    kinds = {not opt.param_groups[0].get("fused") for m in models
             for opt in (m.actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer)}
    if len(kinds) != 1:
        raise ValueError("lockstep runs must share their Adam: all fused (LeanSAC's) or all SB3's per-tensor Adam")
    return kinds.pop()


class StackedAdam:
    """Adam of N runs' stacked parameters (:mod:`capctl.agents.lockstep`): PyTorch's fused Adam on
    each run's slices, with per-run learning rates; with ``per_tensor``, SB3's own per-tensor Adam
    instead (``lockstep-sb3adam`` learners).

    The moments live stacked like the parameters; runs that share a learning rate and a step count
    (normally all of them) are updated by one call. ``per_tensor`` runs the operations of SB3's Adam
    (torch's single-tensor Adam on the CPU) on all runs' parameters laid out in one flat buffer
    (:meth:`_lay_out_flat`), or on some runs' slices when the runs' learning rates or step counts
    part (:meth:`_per_tensor_step`).
    """

    def __init__(self, params: list[th.Tensor], moments: list[tuple[th.Tensor, th.Tensor]], steps: list[float],
                 betas: tuple[float, float], eps: float, per_tensor: bool = False, weight_decay: float = 0.0) -> None:
        self.params = params
        self.exp_avg = [m[0] for m in moments]
        self.exp_avg_sq = [m[1] for m in moments]
        self.steps = list(steps)  # per run
        self.betas, self.eps = betas, eps
        self.per_tensor, self.weight_decay = per_tensor, weight_decay
        self._flat: tuple[th.Tensor, ...] | None = None
        if per_tensor:
            self._lay_out_flat()
        # per tensor, its N per-run views, made once (unbinding every step cost ~1.5 % of an N = 8
        # update); the gradients are new tensors every step (zero_grad sets them to None)
        self._views = [[t.unbind(0) for t in ts] for ts in ([p.data for p in params], self.exp_avg, self.exp_avg_sq)]

    def _lay_out_flat(self) -> None:
        """SB3's Adam over all runs at once on one buffer each for the parameters, the two moments,
        the gradients and the denominator (the stacked tensors become views of them), so that a step
        is its six element-wise operations once, not once per tensor (as
        :class:`~capctl.agents.lean_adam._Flat` lays out one run's optimizer)."""
        sizes = [p.numel() for p in self.params]

        def flat(tensors: list[th.Tensor]) -> tuple[th.Tensor, list[th.Tensor]]:
            with th.no_grad():
                buf = th.cat([t.detach().reshape(-1) for t in tensors])
            return buf, [v.view_as(t) for v, t in zip(buf.split(sizes), tensors, strict=True)]

        p_buf, p_views = flat(self.params)
        for p, v in zip(self.params, p_views, strict=True):
            p.data = v  # the same tensor objects (the stacks hold them), their values on the buffer
        m_buf, self.exp_avg = flat(self.exp_avg)
        v_buf, self.exp_avg_sq = flat(self.exp_avg_sq)
        self._flat = (p_buf, m_buf, v_buf, th.empty_like(p_buf), th.empty_like(p_buf))

    def step(self, lrs: Sequence[float], runs: Sequence[int]) -> None:
        groups: dict[tuple[float, float], list[int]] = {}
        for i in runs:
            groups.setdefault((float(lrs[i]), self.steps[i]), []).append(i)
        n = self.params[0].shape[0]
        if self._flat is not None and len(groups) == 1 and len(next(iter(groups.values()))) == n:
            # every run at one learning rate and step count (the normal case): the buffers whole
            (lr, step), = groups
            p_buf, m_buf, v_buf, g_buf, d_buf = self._flat
            th.cat([p.grad.reshape(-1) for p in self.params], out=g_buf)
            self._per_tensor_step([p_buf], [g_buf], [m_buf], [v_buf], lr, step + 1.0, out=d_buf)
            self.steps = [step + 1.0] * n
            return
        p_views, m_views, v_views = self._views
        g_views = [p.grad.unbind(0) for p in self.params]
        for (lr, step), idx in groups.items():
            # each run's own slices, tensor by tensor, exactly the tensors a single run's fused Adam
            # gets (one call over the stacked tensors would vectorise across runs and round differently)
            pick = (lambda views: views) if len(idx) == n else (lambda views, idx=idx: [views[i] for i in idx])
            ps = [v for views in p_views for v in pick(views)]
            gs = [v for views in g_views for v in pick(views)]
            ms = [v for views in m_views for v in pick(views)]
            vs = [v for views in v_views for v in pick(views)]
            if self.per_tensor:  # some runs' slices (their learning rates or step counts part)
                self._per_tensor_step(ps, gs, ms, vs, lr, step + 1.0)
            else:
                st = [th.tensor(step + 1.0)] * len(ps)  # read, not written, by the kernel
                fused_adam_(ps, gs, ms, vs, st, lr=lr, betas=self.betas, eps=self.eps)
            for i in idx:
                self.steps[i] = step + 1.0

    def _per_tensor_step(self, ps: list[th.Tensor], gs: list[th.Tensor], ms: list[th.Tensor], vs: list[th.Tensor],
                         lr: float, step: float, out: th.Tensor | None = None) -> None:
        """SB3's Adam (:func:`single_tensor_adam_`) on these tensors at step ``step``: each element goes
        through what its own run's Adam does to it, whether the tensors are some runs' slices or all
        runs' flat buffers (``tests/test_lockstep.py`` checks the result against torch's Adam bit for
        bit, on whatever CPU runs the suite). ``out``: a buffer for the denominator (one tensor given)."""
        beta1, beta2 = self.betas
        with th.no_grad():
            for p, g, m, v in zip(ps, gs, ms, vs, strict=True):
                single_tensor_adam_(p, g, m, v, lr=lr, beta1=beta1, beta2=beta2, eps=self.eps,
                                    weight_decay=self.weight_decay, step=step, out=out)

    def zero_grad(self) -> None:
        """As ``Optimizer.zero_grad()`` (set_to_none, what SB3 gets): backward then hands over its
        gradients instead of adding them to zeroed ones (that add and zeroing cost ~4 % of an update)."""
        for p in self.params:
            p.grad = None
