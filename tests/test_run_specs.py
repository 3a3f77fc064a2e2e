"""Typed run specs (capctl.runs): every recorded config reads back as its spec and writes back key
for key, so a run's identity (the sha256 of its config) never moves through them.

Checked on every pinned identity's config (tests/test_identity.py), on every run of the shipped
bundle results/quick/, and on the shapes earlier capctl recorded (fields added later absent).
"""

from __future__ import annotations

import copy
import json
import sqlite3
from pathlib import Path

import pytest
from test_identity import PINNED, current_configs

from capctl.runs import EvaluationSpec, ExpertSpec, LearnerSpec, RecordError, RolloutSpec, spec_of
from capctl.store import repo

ROOT = Path(__file__).resolve().parents[1]
BUNDLE_DB = ROOT / "results" / "quick" / "capctl.db"


@pytest.fixture(scope="module")
def configs(tmp_path_factory) -> dict[str, dict]:
    return current_configs(tmp_path_factory.mktemp("specs"))


def _kind(name: str) -> str:
    return name.split("/")[0]


def test_every_pinned_config_round_trips_with_its_pinned_hash(configs):
    pinned = json.loads(PINNED.read_text(encoding="utf-8"))
    assert set(configs) == set(pinned)
    for name, cfg in configs.items():
        spec = spec_of(_kind(name), cfg)
        assert type(spec).KIND == _kind(name)
        again = spec.to_record()
        assert again == cfg, name
        assert repo.config_hash(again) == pinned[name], name
        assert type(spec).from_record(again) == spec  # a value: equal specs, equal records


def test_every_run_of_the_shipped_bundle_round_trips():
    con = sqlite3.connect(f"file:{BUNDLE_DB}?mode=ro&immutable=1", uri=True)
    rows = con.execute("SELECT id, kind, config, config_hash FROM runs").fetchall()
    con.close()
    assert {k for _, k, _, _ in rows} >= {"expert", "evaluation", "rollout"}
    for rid, kind, text, h in rows:
        cfg = json.loads(text)
        again = spec_of(kind, cfg).to_record()
        assert again == cfg, rid
        assert repo.config_hash(again) == h, rid  # the hash the bundle recorded


def test_attributes_say_what_the_dict_paths_said(configs):
    ex = spec_of("expert", configs["expert/quick/1/sac/refined/seed0"])
    assert isinstance(ex, ExpertSpec) and ex.algo.kind == "sac" and ex.reward == "refined"
    assert ex.trainer == "lean" and ex.selection is not None and ex.selection.rule == "best_validation"
    assert ex.algo.net_arch == tuple(configs["expert/quick/1/sac/refined/seed0"]["algo"]["net_arch"])
    sb3 = spec_of("expert", configs["expert/quick/1/sac/refined/seed0/sb3"])
    assert sb3.trainer == "sb3" and "trainer" not in sb3.to_record()
    ddpg = spec_of("expert", configs["expert/quick/1/ddpg/refined/seed0"])
    assert ddpg.algo.kind == "ddpg" and ddpg.trainer == "sb3"
    assert spec_of("expert", configs["expert/smoke/1/sac/refined/seed0"]).selection is None  # smoke: final model
    ev = spec_of("evaluation", configs["evaluation/quick/1/run1/step300"])
    assert isinstance(ev, EvaluationSpec) and ev.policy_run == 1 and ev.policy_step == 300 and ev.controller is None
    assert ev.env.eval_horizon_s == ev.horizon_s
    pd = spec_of("evaluation", configs["evaluation/smoke/1/pd"])
    assert pd.controller == "pd" and pd.policy_step is None and pd.horizon_s == 20.0
    ro = spec_of("rollout", configs["rollout/quick/1/expert1"])
    assert isinstance(ro, RolloutSpec) and ro.expert_run == 1 and ro.controller is None and ro.expert_step is None
    buf = [n for n in configs if n.startswith("learner/quick/1/gail-sac/buffer") and "bufferall" not in n][0]
    ln = spec_of("learner", configs[buf])
    assert isinstance(ln, LearnerSpec) and ln.method == "gail" and ln.learner == "sac"
    assert ln.expert_buffer == configs[buf]["expert_buffer"] and ln.trainer == "lean" and ln.expert_controller is None
    bc = spec_of("learner", configs["learner/quick/1/bc-sac/bufferall/rollout2"])
    assert bc.method == "bc" and bc.learner is None and bc.total_timesteps is None and bc.trainer == "sb3"
    assert bc.imitation.bc_net_arch == tuple(configs["learner/quick/1/bc-sac/bufferall/rollout2"]["imitation"]
                                             ["bc_net_arch"])


def test_records_of_earlier_capctl_round_trip(configs):
    """Fields added after a run was recorded are absent from its record: they read as the default
    that leaves them out again (the imitation's ablation_expert_buffer, bc62bf4; the validation's
    ``every``; a controller's rollouts and their learners)."""
    old = copy.deepcopy(configs["learner/quick/1/gail-sac/bufferall/rollout2"])
    del old["imitation"]["ablation_expert_buffer"]
    spec = spec_of("learner", old)
    assert spec.imitation.ablation_expert_buffer == 2000  # the default it ran with
    assert spec.to_record() == old and repo.config_hash(spec.to_record()) == repo.config_hash(old)
    new = spec_of("learner", configs["learner/quick/1/gail-sac/bufferall/rollout2"])
    assert new != spec  # what was recorded is part of the value

    every = copy.deepcopy(configs["expert/quick/1/sac/refined/seed0"])
    every["selection"]["every"] = 5000
    assert spec_of("expert", every).selection.every == 5000 and spec_of("expert", every).to_record() == every

    env = configs["evaluation/smoke/1/pd"]["env"]
    ctrl = {"kind": "rollout", "experiment": "1", "expert_run": None, "controller": "pd", "episodes": 2,
            "timesteps": None, "seed": 0, "deterministic": True, "env": env}  # as _controller_rollout records it
    ro = spec_of("rollout", ctrl)
    assert ro.controller == "pd" and ro.to_record() == ctrl
    at = {**configs["rollout/quick/1/expert1"], "expert_step": 300}
    assert spec_of("rollout", at).expert_step == 300 and spec_of("rollout", at).to_record() == at
    lc = {**configs["learner/quick/1/gail-sac/bufferall/rollout2"], "expert_controller": "pd", "expert_run": None}
    assert spec_of("learner", lc).expert_controller == "pd" and spec_of("learner", lc).to_record() == lc


@pytest.mark.parametrize("where", ["top", "algo", "imitation", "selection"])
def test_a_record_with_an_unknown_key_is_refused(configs, where):
    """Refused, not kept: a key the spec would drop on the way back moves the run's identity silently."""
    cfg = copy.deepcopy(configs["learner/quick/1/gail-sac/bufferall/rollout2" if where == "imitation"
                                else "expert/quick/1/sac/refined/seed0"])
    target = cfg if where == "top" else cfg[where]
    target["colour"] = "blue"
    with pytest.raises(RecordError, match="colour"):
        spec_of(cfg["kind"], cfg)


def test_a_record_of_another_kind_or_lacking_a_key_is_refused(configs):
    cfg = configs["expert/quick/1/sac/refined/seed0"]
    with pytest.raises(RecordError, match="lacks key"):
        spec_of("expert", {k: v for k, v in cfg.items() if k != "seed"})
    with pytest.raises(RecordError):
        spec_of("evaluation", cfg)
    with pytest.raises(RecordError, match="no run spec"):
        spec_of("sweep", cfg)
    algo = {k: v for k, v in cfg["algo"].items() if k != "kind"}  # a field with no default: required
    with pytest.raises(RecordError, match="lacks key"):
        spec_of("expert", {**cfg, "algo": algo})


def test_the_env_is_kept_as_recorded_and_rebuilds(configs):
    from capctl.config import load_matrix
    from capctl.errors import ConfigError

    cfg = configs["expert/quick/8/sac/refined/seed0"]
    spec = spec_of("expert", cfg)
    assert spec.env.to_record() == cfg["env"] and spec.env.problem() is None
    assert spec.env.perturbations == tuple(p["name"] for p in cfg["env"]["perturbations"])
    m = load_matrix(ROOT / "experiments.toml")
    assert spec.env.spec(m.env.model_path.parent) == m.env_spec("8", profile="quick")
    old = copy.deepcopy(cfg)
    for p in old["env"]["perturbations"]:
        p["params"].pop("frame", None)  # the pre-fix misalignment: readable, never rebuilt
    bad = spec_of("expert", old)
    assert bad.to_record() == old and "without its frame" in bad.env.problem()
    with pytest.raises(ConfigError, match="without its frame"):
        bad.env.spec(m.env.model_path.parent)
