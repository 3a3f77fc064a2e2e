"""LeanSAC's update is SB3's SAC update: same parameters after the same batch."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from capctl import pipeline
from capctl.agents import experts
from capctl.agents.lean_sac import LeanSAC
from capctl.config import load_matrix


@pytest.fixture(scope="module")
def spec():
    return load_matrix().env_spec("1", profile="smoke")


def _pair(spec):
    """An SB3 SAC and a LeanSAC with identical parameters, optimizer states and replay buffers."""
    torch.set_num_threads(1)
    ref = SAC("MlpPolicy", experts.make_env(spec), seed=0, device="cpu", batch_size=64, learning_starts=50,
              buffer_size=2000, learning_rate=1e-3)
    ref.learn(300)  # fills the buffer, trains the optimizers a little, tunes ent_coef
    lean = LeanSAC("MlpPolicy", experts.make_env(spec), seed=0, device="cpu", batch_size=64, learning_starts=50,
                   buffer_size=2000, learning_rate=1e-3)
    lean.learn(1)
    lean.set_parameters(ref.get_parameters(), exact_match=True)
    lean.log_ent_coef.data.copy_(ref.log_ent_coef.data)
    for name in ("actor", "critic"):
        getattr(lean, name).optimizer.load_state_dict(copy.deepcopy(getattr(ref, name).optimizer.state_dict()))
    lean.ent_coef_optimizer.load_state_dict(copy.deepcopy(ref.ent_coef_optimizer.state_dict()))
    for opt in (lean.actor.optimizer, lean.critic.optimizer, lean.ent_coef_optimizer):
        for group in opt.param_groups:  # load_state_dict copied SB3's per-tensor setting: restore LeanSAC's
            group["fused"], group["foreach"] = True, None
    lean.critic_target.load_state_dict(ref.critic_target.state_dict())
    lean.replay_buffer = copy.deepcopy(ref.replay_buffer)
    lean._current_progress_remaining = ref._current_progress_remaining
    return ref, lean


def _state(model) -> dict[str, torch.Tensor]:
    out = {f"policy.{k}": v.clone() for k, v in model.policy.state_dict().items()}
    out["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return out


def test_one_update_equals_sb3(spec):
    ref, lean = _pair(spec)
    before = _state(ref)
    assert all(torch.equal(before[k], v) for k, v in _state(lean).items())
    wrapper_steps = []  # LeanSAC calls the fused kernel itself: the Optimizer.step wrapper stays unused
    for opt in (lean.actor.optimizer, lean.critic.optimizer, lean.ent_coef_optimizer):
        opt.step = lambda *a, _step=opt.step, **k: (wrapper_steps.append(1), _step(*a, **k))[1]
    for model in (ref, lean):
        np.random.seed(7)  # the same batch indices from identical buffers (LeanSAC gathers them itself)
        torch.manual_seed(123)  # the same actor noise
        model.train(gradient_steps=1, batch_size=64)
    assert wrapper_steps == []
    for name in ("actor", "critic"):  # the optimizers' own state advanced: what a checkpoint saves
        sa, sb = (getattr(m, name).optimizer.state_dict()["state"] for m in (ref, lean))
        assert sa.keys() == sb.keys()
        for k in sa:
            assert float(sb[k]["step"]) == float(sa[k]["step"])
            torch.testing.assert_close(sb[k]["exp_avg_sq"], sa[k]["exp_avg_sq"], rtol=1e-5, atol=1e-12)
    a, b = _state(ref), _state(lean)
    changed = [k for k in a if not torch.equal(a[k], before[k])]
    assert any("critic_target" in k for k in changed) and any("actor" in k for k in changed)
    assert a["log_ent_coef"] != before["log_ent_coef"]  # the entropy coefficient still adapts
    assert lean.actor.optimizer.param_groups[0]["fused"] and not ref.actor.optimizer.param_groups[0].get("fused")
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-6, atol=1e-7, msg=k)


def _denormal_survives() -> bool:
    """Whether a float32 product below the smallest normal number stays non-zero (no FTZ/DAZ)."""
    return (torch.tensor([1e-30]) * torch.tensor([1e-10])).item() != 0.0


def test_denormals_are_flushed_inside_the_update_only(spec):
    from capctl.agents.lean_sac import denormals_flushed

    assert _denormal_survives()
    with denormals_flushed() as supported:
        inside = _denormal_survives()
    assert _denormal_survives()  # off again: the simulator computes as without capctl
    if not supported:
        pytest.skip("this CPU cannot flush denormals")
    assert not inside
    seen = []
    _, lean = _pair(spec)
    weight = next(lean.critic.parameters())
    weight.register_hook(lambda g: seen.append(_denormal_survives()))  # runs in the update's backward
    lean.train(gradient_steps=2, batch_size=64)
    assert seen == [False, False]  # the update ran flushed...
    assert _denormal_survives()  # ...and the process is as before


def test_saved_model_loads_in_plain_sb3_and_acts_the_same(spec, tmp_path):
    ref, lean = _pair(spec)
    lean.learn(100, reset_num_timesteps=False)
    lean.save(tmp_path / "lean.zip")
    plain = SAC.load(tmp_path / "lean.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(6, lean.observation_space.shape[0])).astype(np.float32)
    np.testing.assert_array_equal(plain.predict(obs, deterministic=True)[0], lean.predict(obs, deterministic=True)[0])
    # the lazily converted losses read like SB3's floats
    assert isinstance(float(lean.logger.name_to_value["train/critic_loss"]), float)
    # and the other way: an SB3 model's zip (per-tensor Adam) goes on as LeanSAC, with fused Adam
    ref.save(tmp_path / "sb3.zip")
    again = LeanSAC.load(tmp_path / "sb3.zip", device="cpu")
    for opt in (again.actor.optimizer, again.critic.optimizer, again.ent_coef_optimizer):
        assert opt.param_groups[0]["fused"] is True and opt.param_groups[0]["foreach"] is None
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], ref.predict(obs, deterministic=True)[0])


def test_whole_training_follows_sb3(spec):
    """With SB3's own Adam, a LeanSAC run is SB3's run: same transitions collected (through the lean
    trainers' FreshInfoVecEnv, across the episode boundary at step 200), same parameters."""
    torch.set_num_threads(1)
    kw = dict(seed=3, device="cpu", batch_size=64, learning_starts=100, buffer_size=2000, learning_rate=1e-3)
    # each model seeds torch's global generator when built: build and train one after the other
    ref = SAC("MlpPolicy", experts.make_env(spec), **kw)
    ref.learn(400)
    env = experts._vec(experts.make_env(spec), "lean")
    assert isinstance(env, experts.FreshInfoVecEnv)
    lean = LeanSAC("MlpPolicy", env, policy_kwargs={"optimizer_kwargs": {"fused": False}}, **kw)
    lean.learn(400)
    assert ref.replay_buffer.dones[:400].any()  # an episode ended (and the env was reset) in between
    for name in ("actions", "observations", "next_observations", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(lean.replay_buffer, name)[:400], getattr(ref.replay_buffer, name)[:400],
                                      err_msg=name)
    a, b = _state(ref), _state(lean)
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-6, msg=k)


def test_cli_trains_with_the_lean_trainer_and_records_it(tmp_path):
    import sqlite3

    from typer.testing import CliRunner

    from capctl.cli import app

    res = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(res), "train", "expert", "--exp", "1", "--profile", "smoke",
                                 "--trainer", "lean"])
    assert r.exit_code == 0, r.output
    con = sqlite3.connect(res / "capctl.db")
    (cfg,) = con.execute("select json_extract(config, '$.trainer') from runs").fetchone()
    assert cfg == "lean"
    r = CliRunner().invoke(app, ["--results", str(res), "train", "expert", "--exp", "1", "--profile", "smoke"])
    assert r.exit_code == 0 and "already trained" in r.output, r.output  # lean is the default for SAC
    r = CliRunner().invoke(app, ["--results", str(res), "train", "expert", "--exp", "1", "--profile", "smoke",
                                 "--trainer", "sb3"])
    assert r.exit_code == 0 and "finished" in r.output  # SB3's own trainer is another config: trained anew
    assert con.execute("select count(*) from runs where kind='expert'").fetchone()[0] == 2
    (cfg,) = con.execute("select json_extract(config, '$.trainer') from runs where id = 2").fetchone()
    assert cfg is None  # SB3 runs record no trainer, as before the default changed
    r = CliRunner().invoke(app, ["--results", str(res), "train", "expert", "--exp", "1", "--trainer", "fast"])
    assert r.exit_code == 2 and "unknown trainer 'fast'" in r.output
    r = CliRunner().invoke(app, ["--results", str(res), "train", "expert", "--exp", "1", "--algo", "ddpg",
                                 "--trainer", "lockstep"])
    assert r.exit_code == 2 and "for SAC experts" in r.output
    m = load_matrix()
    assert pipeline.expert_config(m, "1", "sac", None, 0, "smoke", None)["trainer"] == "lean"


def _one_storage(tensors) -> bool:
    return len({t.untyped_storage().data_ptr() for t in tensors}) == 1


def test_sb3_adam_on_flat_buffers_is_sb3s_bit_for_bit_through_save_and_load(spec, tmp_path):
    """SB3's per-tensor Adam laid out flat (``lean_adam._Flat``, what ``lean-sb3adam`` trains with),
    the critic targets' Polyak update too: the parameters, targets, moments and step counts after
    400 steps are SB3's bit for bit, the optimizers really ran on the flat buffers, and a saved and
    reloaded model (new optimizer state, flattened afresh) goes on as SB3's reloaded model does, bit
    for bit."""
    torch.set_num_threads(1)
    kw = dict(seed=3, device="cpu", batch_size=64, learning_starts=100, buffer_size=2000, learning_rate=1e-3)
    ref = SAC("MlpPolicy", experts.make_env(spec), **kw)
    ref.learn(400)
    lean = LeanSAC("MlpPolicy", experts._vec(experts.make_env(spec), "lean"),
                   policy_kwargs={"optimizer_kwargs": {"fused": False}}, **kw)
    lean.learn(400)

    def same(a, b):
        sa, sb = _state(a), _state(b)
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), k
        for name in ("actor", "critic"):
            oa, ob = (getattr(m, name).optimizer.state_dict()["state"] for m in (a, b))
            for i in oa:
                for key in ("exp_avg", "exp_avg_sq", "step"):
                    assert torch.equal(oa[i][key], ob[i][key]), (name, i, key)

    def flat(model):
        for name in ("actor", "critic"):
            opt = getattr(model, name).optimizer
            params = list(opt.param_groups[0]["params"])
            assert _one_storage(params), name
            assert _one_storage(opt.state[p]["exp_avg"] for p in params)
            assert _one_storage(opt.state[p]["step"] for p in params)
            assert not opt.param_groups[0]["fused"]
        assert _one_storage(model.critic_target.parameters())  # the Polyak update on flat buffers too
        ent = model.ent_coef_optimizer
        assert ent.state[model.log_ent_coef]["exp_avg"]._base is not None  # the entropy coefficient's too

    same(ref, lean)
    flat(lean)
    assert not _one_storage(ref.critic.parameters())  # SB3's own: one tensor each
    for name, m in (("ref", ref), ("lean", lean)):
        m.save(tmp_path / f"{name}.zip")
        m.save_replay_buffer(tmp_path / f"{name}-buffer.pkl")
    again = {}
    for name, cls, env in (("ref", SAC, experts.make_env(spec)),
                           ("lean", LeanSAC, experts._vec(experts.make_env(spec), "lean"))):
        m = cls.load(tmp_path / f"{name}.zip", env=env, device="cpu")
        m.load_replay_buffer(tmp_path / f"{name}-buffer.pkl")
        m.set_random_seed(11)
        m.learn(200, reset_num_timesteps=False)
        again[name] = m
    same(again["ref"], again["lean"])
    flat(again["lean"])
