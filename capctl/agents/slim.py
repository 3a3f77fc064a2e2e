"""Weights-only policies: what re-evaluating a deterministic policy needs, and nothing else.

A results bundle (:mod:`capctl.store.bundle`) ships each expert's and learner's handed-on model as
one small file instead of the SB3 zip: the state dict of the policy's deterministic path (SAC and
DDPG: the actor; PPO: the policy network and its action head), without critics, critic targets,
actor targets, value heads or optimizer states, plus the observation and action spaces as tensors.
It is written with ``torch.save`` into memory (so its bytes do not depend on a file name: the same
weights give the same file, which makes content-addressed names stable) and read back with
``torch.load(weights_only=True)``: loading it runs no pickled code.

Only SB3's public API is used: the algorithm's ``policy_aliases["MlpPolicy"]`` class, built as the
algorithm builds it, then ``nn.Module.state_dict`` / ``load_state_dict``.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from capctl.agents import experts
from capctl.config import AlgoSpec
from capctl.errors import CapctlError

__all__ = ["FORMAT", "SlimModel", "algo_spec", "policy_bytes", "reduce_model_file", "load_model"]

#: ``meta["format"]`` of a model artifact in this format (anything else is an SB3 zip).
FORMAT = "capctl-policy-v1"

#: state-dict prefixes the deterministic action never reads, per algorithm kind
_DROPPED = {
    "sac": ("critic.", "critic_target."),
    "ddpg": ("critic.", "critic_target.", "actor_target."),
    "td3": ("critic.", "critic_target.", "actor_target."),
    "ppo": ("value_net.", "mlp_extractor.value_net.", "vf_features_extractor."),
}


@dataclass
class SlimModel:
    """What :func:`capctl.agents.experts.policy_function` needs of a model: its ``policy``."""

    policy: BasePolicy


def algo_spec(d: dict[str, Any]) -> AlgoSpec:
    """The AlgoSpec a run recorded in its config (JSON lists back to tuples)."""
    d = dict(d)
    d["net_arch"] = tuple(d["net_arch"])
    return AlgoSpec(**d)


def _box(space: spaces.Box) -> dict[str, torch.Tensor]:
    return {"low": torch.as_tensor(np.asarray(space.low)), "high": torch.as_tensor(np.asarray(space.high))}


def _unbox(d: dict[str, torch.Tensor]) -> spaces.Box:
    low, high = d["low"].numpy(), d["high"].numpy()
    return spaces.Box(low=low, high=high, dtype=low.dtype)


def _kept(kind: str, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    if kind not in _DROPPED:
        raise CapctlError(f"no weights-only format for {kind!r} policies")
    return {k: v.detach().clone().contiguous() for k, v in state.items() if not k.startswith(_DROPPED[kind])}


def policy_bytes(model, kind: str) -> bytes:
    """The weights-only file of an SB3 model's policy (``kind``: the algorithm, ``sac``, ``ddpg``, ``ppo``)."""
    payload = {"format": FORMAT, "algo": kind, "observation_space": _box(model.observation_space),
               "action_space": _box(model.action_space), "state_dict": _kept(kind, model.policy.state_dict())}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def _build_policy(algo: AlgoSpec, obs_space: spaces.Box, act_space: spaces.Box) -> BasePolicy:
    cls = experts.ALGORITHMS[algo.kind].policy_aliases["MlpPolicy"]
    return cls(obs_space, act_space, lambda _: 0.0, net_arch=list(algo.net_arch))


def _load_bytes(algo: AlgoSpec, data: bytes | Path) -> SlimModel:
    torch.set_num_threads(1)
    src = io.BytesIO(data) if isinstance(data, bytes) else data
    try:
        payload = torch.load(src, weights_only=True, map_location="cpu")
    except Exception as exc:  # not a torch file, or one with pickled objects
        raise CapctlError(f"not a {FORMAT} weights file: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CapctlError(f"not a {FORMAT} weights file")
    if payload["algo"] != algo.kind:
        raise CapctlError(f"weights of a {payload['algo']} policy, the run's algorithm is {algo.kind}")
    policy = _build_policy(algo, _unbox(payload["observation_space"]), _unbox(payload["action_space"]))
    missing, unexpected = policy.load_state_dict(payload["state_dict"], strict=False)
    dropped = _DROPPED[algo.kind]
    if unexpected or any(not k.startswith(dropped) for k in missing):
        raise CapctlError(f"weights do not fit the run's {algo.kind} policy (net_arch {list(algo.net_arch)}): "
                          f"missing {[k for k in missing if not k.startswith(dropped)]}, unexpected {unexpected}")
    policy.set_training_mode(False)
    return SlimModel(policy)


def load_model(algo: AlgoSpec, path: Path) -> SlimModel:
    """The policy of a weights-only file (the caller has verified it against the database's sha256)."""
    return _load_bytes(algo, Path(path))


def reduce_model_file(algo: AlgoSpec, path: Path, n_check: int = 256) -> bytes:
    """The weights-only file of an SB3 zip, checked: its deterministic actions on ``n_check``
    observations drawn over the observation space equal the zip's, bit for bit."""
    model = experts.load_model(algo, Path(path))
    data = policy_bytes(model, algo.kind)
    slim = _load_bytes(algo, data)
    space = model.observation_space
    rng = np.random.default_rng(0)
    low = np.maximum(space.low, -10.0)
    high = np.minimum(space.high, 10.0)
    obs = rng.uniform(low, high, size=(n_check, *space.shape)).astype(np.float32)
    a, b = experts.policy_function(model)(obs), experts.policy_function(slim)(obs)
    if not np.array_equal(a, b):
        raise CapctlError(f"the weights-only policy of {path} does not act as the model does "
                          f"(max |diff| {float(np.abs(a - b).max()):.3g}): not shipping it")
    return data
