"""Are two runs the same computation? Their checkpoints compared at every step both saved.

    python studies/same_computation.py --results DIR RUN_A RUN_B

For each step where both runs saved a checkpoint (an SB3 zip), every tensor of the saved policy
(actor, critics, target critics) and the entropy coefficient is compared, and for GAIL learners
the discriminator saved with it (its reward net's weights): printed per step, the number of
tensors that differ and the largest absolute difference over all of them. Two runs that
compute the same thing (issue 19: ``--trainer lean-sb3adam`` against ``--trainer sb3``, one seed,
one rollout run) give 0 tensors differing at every step; the fused-Adam lean learner against SB3's
drifts apart from its first updates. Each file is checked against its recorded sha256 before it is
read (``repo.verified_artifact_path``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from stable_baselines3.common.save_util import load_from_zip_file

from capctl.store import repo
from capctl.store.db import Store, default_db_url


def checkpoints(store: Store, run_id: int, kind: str = "checkpoint") -> dict[int, Path]:
    return {int(a.step): repo.verified_artifact_path(store, a) for a in repo.artifacts_of(store, run_id, kind)}


def tensors(path: Path) -> dict[str, torch.Tensor]:
    """The policy's tensors of an SB3 zip, with the entropy coefficient where it is learned."""
    _, params, pytorch_variables = load_from_zip_file(path, device="cpu")
    out = {f"policy.{k}": v for k, v in params["policy"].items()}
    out.update({k: v for k, v in (pytorch_variables or {}).items() if isinstance(v, torch.Tensor)})
    return out


def discriminator(path: Path) -> dict[str, torch.Tensor]:
    """A GAIL learner's saved discriminator: its reward net's tensors."""
    return {f"discriminator.{k}": v for k, v in torch.load(path, weights_only=True)["reward_net"].items()}


def compare(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> tuple[int, float, int]:
    """(tensors that differ, their largest absolute difference, tensors compared)."""
    if a.keys() != b.keys():
        raise SystemExit(f"the two checkpoints hold different tensors: {sorted(a.keys() ^ b.keys())}")
    diffs = [float((a[k].detach().double() - b[k].detach().double()).abs().max())
             for k in a if not torch.equal(a[k], b[k])]
    return len(diffs), max(diffs, default=0.0), len(a)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--db", default=None)
    ap.add_argument("runs", nargs=2, type=int)
    a = ap.parse_args()
    store = Store(a.db or default_db_url(a.results), results_dir=a.results, create=False)
    ca, cb = (checkpoints(store, r) for r in a.runs)
    da, db = (checkpoints(store, r, "discriminator") for r in a.runs)
    common = sorted(ca.keys() & cb.keys())
    if not common:
        raise SystemExit(f"runs {a.runs[0]} and {a.runs[1]} have no checkpoint step in common "
                         f"({sorted(ca)} and {sorted(cb)})")
    print(f"| step | tensors that differ (of all) | largest abs difference | run {a.runs[0]} vs {a.runs[1]} |")
    print("| ---: | ---: | ---: | --- |")
    for step in common:
        ta, tb = tensors(ca[step]), tensors(cb[step])
        if step in da and step in db:
            ta, tb = {**ta, **discriminator(da[step])}, {**tb, **discriminator(db[step])}
        n, worst, total = compare(ta, tb)
        print(f"| {step:,} | {n} of {total} | {worst:.3g} | {'identical' if n == 0 else 'differ'} |")
    store.dispose()


if __name__ == "__main__":
    main()
