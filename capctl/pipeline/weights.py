"""A run's weights: its candidates by step (checkpoints and final model), loaded as a policy."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from capctl.config import env_spec_from_dict
from capctl.errors import CapctlError, UserError
from capctl.runs import spec_of
from capctl.store import repo
from capctl.store.db import Store


def model_candidates(store: Store, run_id: int) -> dict[int, Any]:
    """An expert run's weights by step: its checkpoints, the best weights validated between them
    (``validation_best``, with ``validation_every``), and its final model in place of the checkpoint
    one update before it at the same step (``final_model`` when the run selects one)."""
    cands = {int(c.step): c for c in repo.artifacts_of(store, run_id, "checkpoint")}
    for c in repo.artifacts_of(store, run_id, "validation_best"):
        cands.setdefault(int(c.step), c)
    final = repo.latest_artifact(store, run_id, "final_model") or repo.latest_artifact(store, run_id, "model")
    if final is not None:
        cands[int(final.step)] = final
    return cands


def _weights_at(store: Store, run, step: int):
    """The artifact holding a run's weights at ``step`` (:func:`model_candidates`), or a UserError
    that lists the steps it has."""
    if run.config.get("method") == "bc":
        raise UserError(f"run {run.id} is a BC learner: it has one policy and no checkpoints; "
                        "evaluate the policy itself (no step)")
    cands = model_candidates(store, run.id)
    if step not in cands:
        raise UserError(f"run {run.id} has no weights at step {step}; it has: "
                        f"{', '.join(str(k) for k in sorted(cands)) or 'none'}")
    return cands[step]


def _load_policy(store: Store, run, model_dir: Path | None = None, checkpoint: int | None = None,
                 step: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """The batched deterministic policy of a finished expert or learner run (sha256-verified); with
    ``checkpoint``, that of its checkpoint at that step; with ``step``, its weights at that step
    (a checkpoint, or the final weights at the last step: :func:`model_candidates`)."""
    from capctl.agents import experts

    if step is not None:
        art = _weights_at(store, run, step)
    elif run.config.get("method") == "bc":
        from capctl.agents.bc import bc_policy_function, load_bc_policy

        art = repo.latest_artifact(store, run.id, "policy")
        if art is None:
            raise CapctlError(f"run {run.id} has no recorded policy artifact")
        icfg = spec_of(run.kind, run.config).imitation
        spec = env_spec_from_dict(run.config["env"], model_dir)
        return bc_policy_function(load_bc_policy(spec, icfg, repo.verified_artifact_path(store, art)))
    elif checkpoint is not None:
        ckpts = {int(c.step): c for c in repo.artifacts_of(store, run.id, "checkpoint")}
        if checkpoint not in ckpts:
            raise UserError(f"run {run.id} has no checkpoint at step {checkpoint}; it has: "
                            f"{', '.join(str(k) for k in sorted(ckpts)) or 'none'}")
        art = ckpts[checkpoint]
    else:
        art = repo.latest_artifact(store, run.id, "model")
    if art is None:
        raise CapctlError(f"run {run.id} has no recorded model artifact")
    return experts.policy_function(_load_weights(store, run, art))


def _load_weights(store: Store, run, art):
    """The model in an expert's or learner's weights artifact (sha256-verified): an SB3 zip, or the
    weights-only file a results bundle ships instead (:mod:`capctl.agents.slim`)."""
    from capctl.agents import experts

    path, algo = repo.verified_artifact_path(store, art), spec_of(run.kind, run.config).algo
    if (art.meta or {}).get("format") is not None:
        from capctl.agents import slim

        if art.meta["format"] != slim.FORMAT:
            raise CapctlError(f"artifact {art.id} ({art.path}) is in an unknown format {art.meta['format']!r}")
        return slim.load_model(algo, path)
    return experts.load_model(algo, path)
