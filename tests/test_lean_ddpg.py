"""LeanDDPG is SB3's DDPG bit for bit, the DDPG experts' default trainer, and its own identity."""

from __future__ import annotations

import dataclasses
import sqlite3

import numpy as np
import pytest
import torch
from stable_baselines3 import DDPG
from typer.testing import CliRunner

from capctl import pipeline, queue
from capctl.agents import experts
from capctl.agents.lean_ddpg import LeanDDPG
from capctl.cli import app
from capctl.config import load_matrix
from capctl.queue import worker
from capctl.store.db import Store


def _train(trainer: str, algo, spec, tmp_path):
    """400 steps, saved, loaded into a fresh model and 300 more: 600 updates in all (enough for some of
    Adam's moments to reach float32's denormal range, where flushing them would part the two)."""
    model = experts.build_model(algo, experts.make_env(spec), seed=3, buffer_size=5000, trainer=trainer)
    model.learn(400)
    model.save(tmp_path / f"{trainer}.zip")
    model.save_replay_buffer(tmp_path / f"{trainer}_rb.pkl")
    model = experts.load_model(algo, tmp_path / f"{trainer}.zip", env=experts.make_env(spec), trainer=trainer)
    model.load_replay_buffer(tmp_path / f"{trainer}_rb.pkl")
    model.learn(300, reset_num_timesteps=False)
    return model, torch.get_rng_state()


def _one_storage(tensors) -> bool:
    return len({t.untyped_storage().data_ptr() for t in tensors}) == 1


def test_lean_ddpg_is_sb3s_ddpg_bit_for_bit_through_save_and_load(tmp_path):
    m = load_matrix()
    spec = m.env_spec("2", profile="smoke")
    algo = dataclasses.replace(m.algorithm("ddpg"), learning_starts=100)
    ref, ref_rng = _train("sb3", algo, spec, tmp_path)
    lean, lean_rng = _train("lean", algo, spec, tmp_path)
    assert torch.equal(ref_rng, lean_rng)  # the same draws from torch's global stream (the target noise)
    assert type(ref) is DDPG and type(lean) is LeanDDPG
    # the fast path really ran: parameters, targets and moments live in one flat buffer per network
    assert _one_storage(lean.critic.parameters()) and _one_storage(lean.actor_target.parameters())
    assert _one_storage(s["exp_avg"] for s in lean.actor.optimizer.state.values())
    a, b = ref.policy.state_dict(), lean.policy.state_dict()
    assert a.keys() == b.keys() and len(a) == 24  # actor, critic and both targets
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    for name in ("actor", "critic"):
        sa, sb = getattr(ref, name).optimizer.state_dict(), getattr(lean, name).optimizer.state_dict()
        assert sa["param_groups"] == sb["param_groups"]  # lr 1e-4 at the end of the schedule, SB3's Adam options
        for i, st in sa["state"].items():
            for key in ("step", "exp_avg", "exp_avg_sq"):
                assert torch.equal(st[key], sb["state"][i][key]), (name, i, key)
    assert ref._n_updates == lean._n_updates == 600
    for key in ("train/actor_loss", "train/critic_loss", "train/learning_rate"):
        assert float(ref.logger.name_to_value[key]) == float(lean.logger.name_to_value[key])
    # what each acts next, from the same observation, with the same exploration noise
    np.random.seed(11)
    ra = ref._sample_action(0, ref.action_noise)
    np.random.seed(11)
    la = lean._sample_action(0, lean.action_noise)
    assert all(np.array_equal(x, y) for x, y in zip(ra, la, strict=True))
    # a LeanDDPG zip is an ordinary DDPG zip
    lean.save(tmp_path / "lean_final.zip")
    plain = DDPG.load(tmp_path / "lean_final.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(5, *lean.observation_space.shape)).astype(np.float32)
    assert np.array_equal(plain.predict(obs, deterministic=True)[0], lean.predict(obs, deterministic=True)[0])


def test_ddpg_experts_default_to_lean_and_sb3s_keep_their_identity(tmp_path):
    m = load_matrix()
    assert pipeline.default_trainer("ddpg") == "lean"
    assert pipeline.expert_config(m, "2", "ddpg", None, 0, "smoke", None)["trainer"] == "lean"
    assert "trainer" not in pipeline.expert_config(m, "2", "ddpg", None, 0, "smoke", None, "sb3")
    res = tmp_path / "results"
    base = ["--results", str(res), "train", "expert", "--exp", "2", "--algo", "ddpg", "--profile", "smoke",
            "--timesteps", "300", "--no-evaluate"]
    r = CliRunner().invoke(app, base)
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, [*base, "--trainer", "lean"])
    assert r.exit_code == 0 and "already trained" in r.output, r.output  # the default is lean
    r = CliRunner().invoke(app, [*base, "--trainer", "sb3"])
    assert r.exit_code == 0 and "already trained" not in r.output, r.output  # SB3's own: another run
    con = sqlite3.connect(res / "capctl.db")
    rows = con.execute("select id, json_extract(config, '$.trainer'), status from runs where kind = 'expert' "
                       "order by id").fetchall()
    assert rows == [(1, "lean", "finished"), (2, None, "finished")]
    r = CliRunner().invoke(app, [*base, "--trainer", "lockstep"])
    assert r.exit_code == 2 and "the lockstep trainer is for SAC experts" in r.output
    assert con.execute("select count(*) from runs").fetchone()[0] == 2  # refused before anything was written
    con.close()


@pytest.mark.parametrize("named", [True, False])
def test_a_ddpg_job_trains_what_its_spec_says(tmp_path, named):
    """A DDPG job queued today names lean; one queued before (no trainer) still trains SB3's own DDPG."""
    m = load_matrix()
    store = Store(f"sqlite:///{tmp_path / 'capctl.db'}", tmp_path)
    spec = {"exp": "2", "algo": "ddpg", "reward": None, "seed": 0, "profile": "smoke", "timesteps": 200}
    if named:
        spec["trainer"] = "lean"
    jid, _ = queue.add_job(store, "expert", "2", "expert ddpg exp 2 seed 0", spec)
    job = next(j for j in queue.jobs(store) if j.id == jid)
    run_id = worker.run_job(store, m, job)
    from capctl.store import repo

    cfg = repo.get_run(store, run_id).config
    assert cfg.get("trainer") == ("lean" if named else None)
    store.engine.dispose()
