"""Rollouts, GAIL (SAC and PPO generators), BC and the expert-buffer ablation, with the smoke profile."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from capctl.agents import imitate
from capctl.cli import app
from capctl.config import load_matrix


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """A results directory with a smoke expert and its rollouts, made through the CLI."""
    d = tmp_path_factory.mktemp("imitation") / "results"
    r = _cli(d, "train", "expert", "--exp", "1", "--profile", "smoke", "--seed", "0")
    assert r.exit_code == 0, r.output
    r = _cli(d, "rollout", "--exp", "1", "--episodes", "3")
    assert r.exit_code == 0, r.output
    assert "3 episodes" in r.output
    return d


def _cli(results, *args):
    return CliRunner().invoke(app, ["--results", str(results), *args])


def _db(results):
    con = sqlite3.connect(results / "capctl.db")
    con.row_factory = sqlite3.Row
    return con


def test_rollout_recorded_in_imitations_format(results):
    from imitation.data import serialize

    con = _db(results)
    ro = con.execute("select * from runs where kind='rollout'").fetchone()
    expert = con.execute("select * from runs where kind='expert'").fetchone()
    assert ro["status"] == "finished" and ro["parent_run_id"] == expert["id"]
    art = con.execute("select * from artifacts where run_id=? and kind='rollouts'", (ro["id"],)).fetchone()
    trajs = serialize.load(results / art["path"])
    assert len(trajs) == 3
    import json

    meta = json.loads(art["meta"])
    assert meta["episodes"] == 3 and meta["transitions"] == sum(len(t) for t in trajs)
    assert meta["mean_return"] == pytest.approx(np.mean([t.rews.sum() for t in trajs]))
    assert 0.0 <= meta["mean_duty_cycle"] <= 1.0
    names = {r[0] for r in con.execute("select name from metrics where run_id=?", (ro["id"],))}
    assert {"rollout/episodes", "rollout/transitions", "rollout/mean_return", "rollout/mean_duty_cycle"} <= names
    # the same rollout again is not redone
    r = _cli(results, "rollout", "--exp", "1", "--episodes", "3")
    assert r.exit_code == 0 and "stored rollout run" in r.output


@pytest.mark.parametrize(("args", "algo"), [
    (["--learner", "sac"], "sac"),
    (["--learner", "ppo", "--timesteps", "2048"], "ppo"),
    (["--learner", "sac", "--expert-buffer", "16"], "sac"),
    (["--method", "bc"], "bc"),
])
def test_learner_trains_evaluates_and_is_recorded(results, args, algo):
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", *args)
    assert r.exit_code == 0, r.output
    con = _db(results)
    run = con.execute("select * from runs where kind='learner' order by id desc").fetchone()
    assert run["status"] == "finished" and run["algo"] == algo
    kinds = {x[0] for x in con.execute("select kind from artifacts where run_id=?", (run["id"],))}
    names = {x[0] for x in con.execute("select distinct name from metrics where run_id=?", (run["id"],))}
    if algo == "bc":
        assert "policy" in kinds and {"bc/loss", "bc/neglogp"} <= names
    else:
        assert "model" in kinds
        assert {"train/true_episode_reward", "disc/disc_loss", "disc/disc_acc"} <= names
    if "--expert-buffer" in args:
        n = con.execute("select value from metrics where run_id=? and name='disc/n_expert'", (run["id"],)).fetchone()
        assert n[0] == 16  # the discriminator draws from the 16 kept transitions
    ev = con.execute("select * from runs where kind='evaluation' and parent_run_id=?", (run["id"],)).fetchone()
    assert ev["status"] == "finished"
    assert con.execute("select count(*) from eval_results where run_id=?", (ev["id"],)).fetchone()[0] == 6


def test_learner_model_is_an_ordinary_sb3_zip(results):
    from stable_baselines3 import SAC

    con = _db(results)
    run = con.execute("select id from runs where kind='learner' and algo='sac' order by id").fetchone()
    art = con.execute("select path from artifacts where run_id=? and kind='model'", (run[0],)).fetchone()
    model = SAC.load(results / art[0], device="cpu")
    assert model.predict(np.zeros(model.observation_space.shape, np.float32), deterministic=True)[0].shape == (3,)


def test_imitate_without_rollouts_says_which_command(tmp_path):
    r = _cli(tmp_path / "r", "imitate", "--exp", "2", "--profile", "smoke")
    assert r.exit_code == 2
    assert f"capctl --results {tmp_path / 'r'} rollout --exp 2" in r.output  # the command, this one's --results


def test_relabeling_changes_the_rewards_sac_trains_on(results):
    """SAC's sampled rewards follow the discriminator of now, not the one at collection time."""
    m = load_matrix()
    spec = m.env_spec("1", profile="smoke")
    con = _db(results)
    art = con.execute("select path from artifacts where kind='rollouts'").fetchone()
    demos = imitate.load_transitions(results / art[0])
    g = imitate.build_gail(m.algorithm("sac"), "sac", spec, demos, m.imitation_for("smoke"), seed=0,
                           total_timesteps=400, log_dir=results / "tmp-log", buffer_size=2000, learning_starts=100)
    g.round()
    buf = g.gen.replay_buffer
    assert isinstance(buf, imitate.ReplayBufferRewardWrapper)
    inner = buf.replay_buffer
    n = inner.pos
    stored = inner.rewards[:n, 0].copy()  # not computed at collection time (gail.not_computed): NaN
    torch.manual_seed(0)
    np.random.seed(0)
    before = buf.sample(256).rewards.numpy().ravel()
    # the same indices again, after the discriminator changes
    with torch.no_grad():
        for p in g.trainer._reward_net.parameters():
            p.add_(torch.randn_like(p))
    np.random.seed(0)
    after = buf.sample(256).rewards.numpy().ravel()
    assert not np.allclose(before, after), "sampled rewards did not follow the discriminator"
    # and they are GAIL's processed reward of the current discriminator, not the stored ones
    np.random.seed(0)
    s = inner.sample(256)
    expect = g.reward(s.observations.numpy(), s.actions.numpy(), s.next_observations.numpy(),
                      s.dones.numpy().ravel())
    np.testing.assert_allclose(after, expect, rtol=1e-5, atol=1e-6)
    assert n > 0 and np.isnan(stored).all() and np.isfinite(before).all() and np.isfinite(after).all()
    # the lean reward function is imitation's predict_processed, bit for bit
    fast = g.reward_fn_holder["fn"](s.observations.numpy(), s.actions.numpy(), s.next_observations.numpy(),
                                    s.dones.numpy().ravel())
    np.testing.assert_array_equal(fast, expect)
    assert not g.trainer.reward_train.training  # kept in eval mode between discriminator updates


def test_pd_rollouts_feed_a_learner_that_is_no_paper_row(tmp_path):
    """Demonstrations from the PD baseline: its own actions, a learner that trains on them (recorded as
    imitating "pd"), never picked by default and never a row of the paper's tables."""
    from imitation.data import serialize

    from capctl.config import load_matrix
    from capctl.evaluation.runner import make_controller

    d = tmp_path / "results"
    r = _cli(d, "rollout", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--episodes", "2")
    assert r.exit_code == 0, r.output
    assert "--rollout" in r.output
    con = _db(d)
    ro = con.execute("select * from runs where kind='rollout'").fetchone()
    assert ro["parent_run_id"] is None and ro["algo"] == "pd" and ro["profile"] == "smoke"
    art = con.execute("select * from artifacts where run_id=? and kind='rollouts'", (ro["id"],)).fetchone()
    trajs = serialize.load(d / art["path"])
    pd = make_controller(load_matrix().env_spec("1", profile="smoke"), "pd")
    for t in trajs:  # the recorded actions are the controller's on the recorded observations
        np.testing.assert_allclose(t.acts, pd.act(t.obs[:-1]), rtol=0, atol=1e-6)
    # the default rollouts of `imitate` are a SAC expert's: PD rollouts only when named
    r = _cli(d, "imitate", "--exp", "1", "--profile", "smoke")
    assert r.exit_code == 2 and "no expert rollouts" in r.output
    r = _cli(d, "imitate", "--exp", "1", "--profile", "smoke", "--rollout", str(ro["id"]))
    assert r.exit_code == 0, r.output
    import json

    lr = con.execute("select * from runs where kind='learner'").fetchone()
    cfg = json.loads(lr["config"])
    assert lr["status"] == "finished" and cfg["expert_controller"] == "pd" and cfg["expert_run"] is None
    assert cfg["algo"]["buffer_size"] == load_matrix().profile("smoke").buffer_size
    r = _cli(d, "report", "--table", "2", "--format", "csv", "--missing")  # the learner was evaluated, yet is no row
    assert "no finished GAIL-SAC learner" in r.output
    assert not any(line.startswith("1,learner") for line in r.output.splitlines()), r.output
    # bad input: both sources at once
    r = _cli(d, "rollout", "--exp", "1", "--controller", "pd", "--run", "1")
    assert r.exit_code == 2 and "not both" in r.output


def test_rollout_of_a_named_checkpoint(results):
    """``--checkpoint STEP`` rolls out that checkpoint of the expert (verified), recorded as expert_step."""
    import json

    from imitation.data import serialize
    from stable_baselines3 import SAC

    con = _db(results)
    expert = con.execute("select * from runs where kind='expert'").fetchone()
    ck = con.execute("select * from artifacts where run_id=? and kind='checkpoint' order by step",
                     (expert["id"],)).fetchone()
    r = _cli(results, "rollout", "--exp", "1", "--run", str(expert["id"]), "--checkpoint", str(ck["step"]),
             "--episodes", "2")
    assert r.exit_code == 0, r.output
    ro = con.execute("select * from runs where kind='rollout' order by id desc").fetchone()
    cfg = json.loads(ro["config"])
    assert cfg["expert_step"] == ck["step"] and cfg["expert_run"] == expert["id"]
    art = con.execute("select * from artifacts where run_id=? and kind='rollouts'", (ro["id"],)).fetchone()
    model = SAC.load(results / ck["path"], device="cpu")
    for t in serialize.load(results / art["path"]):
        np.testing.assert_allclose(t.acts, model.predict(t.obs[:-1], deterministic=True)[0], rtol=0, atol=1e-6)
    bad = _cli(results, "rollout", "--exp", "1", "--run", str(expert["id"]), "--checkpoint", "123")
    assert bad.exit_code == 2 and "no checkpoint at step 123" in bad.output and str(ck["step"]) in bad.output
    bad = _cli(results, "rollout", "--exp", "1", "--checkpoint", "300")
    assert bad.exit_code == 2 and "needs --run" in bad.output


def test_evaluate_a_learners_checkpoint_by_step(results):
    """``capctl evaluate --run ID --step N`` on a GAIL-SAC learner: the checkpoint's own numbers; BC refused."""
    from stable_baselines3 import SAC

    from capctl.agents import experts
    from capctl.config import env_spec_from_dict
    from capctl.evaluation.batch import evaluate_policy

    con = _db(results)
    if con.execute("select count(*) from runs where kind='learner' and algo='sac'").fetchone()[0] == 0:
        assert _cli(results, "imitate", "--exp", "1", "--profile", "smoke").exit_code == 0
    (lid,) = con.execute("select id from runs where kind='learner' and algo='sac' order by id").fetchone()
    step, path = con.execute("select step, path from artifacts where run_id=? and kind='checkpoint' order by step",
                             (lid,)).fetchone()
    r = _cli(results, "evaluate", "--run", str(lid), "--step", str(step), "--horizon", "5", "--no-plot")
    assert r.exit_code == 0, r.output
    (eid,) = con.execute("select id from runs where kind='evaluation' and parent_run_id=? and config like "
                         "'%policy_step%'", (lid,)).fetchone()
    got = con.execute("select avg(rms_deg) from eval_results where run_id=?", (eid,)).fetchone()[0]
    import json

    cfg = json.loads(con.execute("select config from runs where id=?", (lid,)).fetchone()[0])
    spec = env_spec_from_dict(cfg["env"]).with_overrides(eval_horizon_s=5.0)
    want = evaluate_policy(spec, experts.policy_function(SAC.load(results / path, device="cpu"))).mean["rms_deg"]
    assert got == pytest.approx(want, abs=1e-9)
    bc = con.execute("select id from runs where kind='learner' and algo='bc'").fetchone()
    if bc is None:
        assert _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--method", "bc").exit_code == 0
        bc = con.execute("select id from runs where kind='learner' and algo='bc'").fetchone()
    b = _cli(results, "evaluate", "--run", str(bc[0]), "--step", "1", "--horizon", "5", "--no-plot")
    assert b.exit_code == 2 and "BC learner" in b.output



def test_a_rollout_write_that_dies_leaves_the_dataset_before_it_whole(tmp_path, monkeypatch):
    """``save_rollouts`` writes beside the target and renames: a write that dies on the way (here:
    imitation's writer has written its files and then fails, as a kill between two files would)
    leaves the earlier dataset as it was, not a half-new one, and the next write replaces both."""
    from imitation.data import serialize
    from imitation.data.types import TrajectoryWithRew

    from capctl.agents import rollouts

    def traj(n, v):
        return TrajectoryWithRew(obs=np.full((n + 1, 3), v, np.float32), acts=np.full((n, 2), v, np.float32),
                                 infos=None, terminal=True, rews=np.full(n, v, np.float32))

    path = tmp_path / "trajectories"
    rollouts.save_rollouts([traj(4, 1.0)], path)
    real_save = serialize.save

    def dies_after_writing(where, trajs):
        real_save(where, trajs)
        raise OSError("killed mid-write")

    monkeypatch.setattr(rollouts.serialize, "save", dies_after_writing)
    with pytest.raises(OSError, match="killed"):
        rollouts.save_rollouts([traj(6, 2.0)], path)
    monkeypatch.setattr(rollouts.serialize, "save", real_save)
    kept = serialize.load(path)
    assert [len(t.acts) for t in kept] == [4] and float(kept[0].rews[0]) == 1.0
    rollouts.save_rollouts([traj(3, 3.0), traj(5, 3.0)], path)  # the next write clears what the dead one left
    assert [len(t.acts) for t in serialize.load(path)] == [3, 5]
    assert not (tmp_path / "trajectories.partial").exists()
