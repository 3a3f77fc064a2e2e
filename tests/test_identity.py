"""A run's identity never changes silently.

A run's identity is the sha256 of its resolved config (``repo.config_hash``): the queue finds
finished experts by it, evaluations and rollouts are reused by it, and ``capctl import`` matches
bundles by it. This module pins the identities of every expert of the matrix (each experiment and
variant, each profile, SAC / DDPG / the previous reward), of PD and run evaluations, of rollouts
and of learners (GAIL-SAC, GAIL-PPO, the smaller expert buffer, BC) against
``tests/data/run_identities.json``.

A change that moves an identity on purpose (for example the misalignment's frame) must update
the file in the same commit and say why; ``python tests/test_identity.py --write`` rewrites it,
and the diff of that file is the list of identities that moved.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from capctl import pipeline
from capctl.config import load_matrix
from capctl.store import repo
from capctl.store.db import Store

REPO_ROOT = Path(__file__).resolve().parents[1]
PINNED = Path(__file__).with_name("data") / "run_identities.json"
PROFILES = ("quick", "smoke", "paper")
EXPERT_VARIANTS = (("sac", None), ("sac", "previous"), ("ddpg", None))


def _matrix():
    return load_matrix(REPO_ROOT / "experiments.toml")


def current_identities(tmp_dir: Path) -> dict[str, str]:
    """Every pinned identity, computed by today's code (a scratch SQLite store for the learners)."""
    return {name: repo.config_hash(cfg) for name, cfg in current_configs(tmp_dir).items()}


def current_configs(tmp_dir: Path) -> dict[str, dict]:
    """The config of every pinned identity, built by today's code (a scratch SQLite store for the learners)."""
    m = _matrix()
    out: dict[str, dict] = {}
    keys = [e.key for e in m.experiments]
    for profile in PROFILES:
        for key in keys:
            for algo, reward in EXPERT_VARIANTS:
                name = f"expert/{profile}/{key}/{algo}/{reward or 'refined'}/seed0"
                if algo == "ddpg":
                    # a DDPG expert under its plain name is SB3's own update, the default until session 20;
                    # the default since (LeanDDPG, SB3's DDPG bit for bit) pinned beside it
                    out[name] = pipeline.expert_config(m, key, algo, reward, 0, profile, None, trainer="sb3")
                    out[name + "/trainer-lean"] = pipeline.expert_config(m, key, algo, reward, 0, profile, None,
                                                                         trainer="lean")
                    name += "/default"
                out[name] = pipeline.expert_config(m, key, algo, reward, 0, profile, None)
            spec = m.env_spec(key, profile=profile)
            out[f"evaluation/{profile}/{key}/pd"] = pipeline.evaluation_config(key, spec, controller="pd")
    for key in keys:
        for trainer in ("sb3", "lockstep"):
            cfg = pipeline.expert_config(m, key, "sac", None, 0, "quick", None, trainer=trainer)
            out[f"expert/quick/{key}/sac/refined/seed0/{trainer}"] = cfg
    out["expert/quick/1/sac/refined/seed2"] = pipeline.expert_config(m, "1", "sac", None, 2, "quick", None)
    out["expert/smoke/1/sac/refined/seed0/timesteps1000"] = pipeline.expert_config(m, "1", "sac", None, 0, "smoke",
                                                                                     1000)

    # the runs that depend on other runs: an expert (id 1) and its rollout (id 2) in a scratch store
    store = Store(f"sqlite:///{tmp_dir / 'identity.db'}", tmp_dir)
    for profile, key in (("quick", "1"), ("smoke", "1"), ("quick", "5")):
        e = m.experiment(key)
        exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
        ecfg = pipeline.expert_config(m, key, "sac", None, 0, profile, None)
        eid = repo.create_run(store, name="expert", kind="expert", experiment_id=exp_id, config=ecfg, versions={},
                              git_commit=None, seed=0, algo="sac", reward="refined", profile=profile)
        repo.finish_run(store, eid)
        spec = pipeline.env_spec_from_dict(ecfg["env"], m.env.model_path.parent)
        if m.profile(profile).eval_horizon_s is not None:
            spec = spec.with_overrides(eval_horizon_s=m.profile(profile).eval_horizon_s)
        out[f"evaluation/{profile}/{key}/run{eid}"] = pipeline.evaluation_config(key, spec, run_id=eid)
        out[f"evaluation/{profile}/{key}/run{eid}/step300"] = pipeline.evaluation_config(key, spec, run_id=eid,
                                                                                         step=300)
        episodes = m.imitation_for(profile).rollout_episodes
        rcfg = pipeline.rollout_config(key, eid, ecfg["env"], episodes=episodes, timesteps=None, seed=0)
        out[f"rollout/{profile}/{key}/expert{eid}"] = rcfg
        rid = repo.create_run(store, name="rollout", kind="rollout", experiment_id=exp_id, config=rcfg, versions={},
                              git_commit=None, seed=0, algo="sac", reward="refined", profile=profile,
                              parent_run_id=eid)
        repo.finish_run(store, rid)
        buf = m.imitation_for(profile).ablation_expert_buffer
        for method, learner, expert_buffer in (("gail", "sac", None), ("gail", "ppo", None), ("gail", "sac", buf),
                                               ("bc", "sac", None)):
            name = f"learner/{profile}/{key}/{method}-{learner}/buffer{expert_buffer or 'all'}/rollout{rid}"
            # a GAIL-SAC learner under its plain name is the lean (fused Adam) one, the default until
            # issue 19's session 19; the default since (lean-sb3adam) and the others pinned beside it
            trainers = ({"": "lean", "/trainer-lean-sb3adam": "lean-sb3adam", "/trainer-sb3": "sb3", "/default": None,
                         "/trainer-lockstep": "lockstep", "/trainer-lockstep-sb3adam": "lockstep-sb3adam"}
                        if (method, learner) == ("gail", "sac") else {"": None})
            for suffix, trainer in trainers.items():
                lcfg, _ = pipeline.learner_config(store, m, exp=key, method=method, learner=learner,
                                                  expert_buffer=expert_buffer, seed=0, profile=profile,
                                                  timesteps=None, rollout_run=rid, trainer=trainer)
                out[name + suffix] = lcfg
    store.engine.dispose()
    return out


@pytest.fixture(scope="module")
def identities(tmp_path_factory) -> dict[str, str]:
    return current_identities(tmp_path_factory.mktemp("identity"))


def test_every_pinned_run_identity_is_unchanged(identities):
    pinned = json.loads(PINNED.read_text(encoding="utf-8"))
    missing = sorted(set(pinned) - set(identities))
    assert not missing, f"identities no longer computed: {missing[:5]}"
    moved = sorted(k for k in pinned if identities[k] != pinned[k])
    assert not moved, (f"{len(moved)} run identities moved (first: {moved[:5]}); if on purpose, rewrite "
                       f"{PINNED.name} with `python tests/test_identity.py --write` and say why in the commit")
    new = sorted(set(identities) - set(pinned))
    assert not new, f"identities not pinned yet: {new[:5]}; pin them with `python tests/test_identity.py --write`"


def test_identities_tell_runs_apart(identities):
    """No two pinned configs share an identity (a hash that ignored a field would collide here)."""
    by_hash: dict[str, list[str]] = {}
    for name, h in identities.items():
        if name.endswith("/default"):  # a default trainer's config is that trainer's config itself
            default = {"expert": "lean", "learner": "lean-sb3adam"}[name.split("/")[0]]  # DDPG's, GAIL-SAC's
            assert h == identities[name.removesuffix("/default") + f"/trainer-{default}"], name
            continue
        by_hash.setdefault(h, []).append(name)
    # a PD evaluation depends on no training budget: profiles with the same env and T share it on purpose
    same = [names for names in by_hash.values() if len(names) > 1
            and not (all(n.startswith("evaluation/") and n.endswith("/pd") for n in names)
                     and len({n.split("/")[2] for n in names}) == 1)]
    assert not same, f"configs with one identity: {same[:3]}"
    assert identities["evaluation/quick/1/pd"] == identities["evaluation/paper/1/pd"]
    assert identities["evaluation/quick/1/pd"] != identities["evaluation/smoke/1/pd"]  # smoke's T is 20 s


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_identity.py --write")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        ids = current_identities(Path(d))
    PINNED.parent.mkdir(exist_ok=True)
    PINNED.write_text(json.dumps(ids, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {len(ids)} identities to {PINNED}")
