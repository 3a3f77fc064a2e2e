"""GAIL-SAC learners on LeanSAC's update and in lockstep: SB3's update, the current discriminator's
rewards, each learner as alone, recorded as runs (CLI, queue, kill and resume)."""

from __future__ import annotations

import copy
import dataclasses
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from typer.testing import CliRunner

from capctl import pipeline, queue
from capctl.agents import imitate
from capctl.agents.gail_lockstep import LockstepGAIL, run_streams
from capctl.agents.lockstep import RunRNG, capture_rng
from capctl.cli import app
from capctl.config import load_matrix
from capctl.store import repo
from capctl.store.db import Store

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def matrix():
    return load_matrix()


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """A results directory with a smoke expert of experiment 1 and its rollouts, made through the CLI."""
    d = tmp_path_factory.mktemp("gail-trainers") / "results"
    for args in (("train", "expert", "--exp", "1", "--profile", "smoke"), ("rollout", "--exp", "1", "--episodes", "3")):
        r = _cli(d, *args)
        assert r.exit_code == 0, r.output
    return d


def _cli(results, *args):
    return CliRunner().invoke(app, ["--results", str(results), *args])


def _db(results):
    con = sqlite3.connect(results / "capctl.db")
    con.row_factory = sqlite3.Row
    return con


@pytest.fixture(scope="module")
def demos(results):
    (path,) = _db(results).execute("select path from artifacts where kind='rollouts'").fetchone()
    return imitate.load_transitions(results / path)


def _gail(matrix, demos, tmp_path, seed=0, trainer="lean", exp="1", total=400, per_round=100):
    cfg = dataclasses.replace(matrix.imitation_for("smoke"), gen_train_timesteps=per_round)
    return imitate.build_gail(matrix.algorithm("sac"), "sac", matrix.env_spec(exp, profile="smoke"), demos, cfg,
                              seed=seed, total_timesteps=total, log_dir=tmp_path / f"log-{trainer}-{seed}-{exp}",
                              buffer_size=2000, learning_starts=100, trainer=trainer)


def _params(gen) -> dict[str, torch.Tensor]:
    out = {k: v.detach().clone() for k, v in gen.policy.state_dict().items()}
    out["log_ent_coef"] = gen.log_ent_coef.detach().clone()
    return out


def _perturb(g, scale=1.0) -> None:
    """Change the discriminator (its reward net's weights), as a discriminator update would."""
    with torch.no_grad():
        for p in g.trainer._reward_net.parameters():
            p.add_(scale * torch.randn_like(p))


# ------------------------------------------------------------------------------------ the lean generator
def test_lean_generator_update_equals_sb3s_with_the_current_rewards(matrix, demos, tmp_path):
    """From the same parameters, optimizer states, replay buffer and discriminator, one update of the
    lean generator equals SB3's own (whose batch imitation's wrapper relabels), after the discriminator
    has moved away from the one that labeled the stored rewards."""
    torch.set_num_threads(1)
    ref = _gail(matrix, demos, tmp_path, trainer="sb3")
    assert type(ref.gen) is imitate.LearnerSB3SAC
    ref.round()  # fills the buffer, trains the generator and the discriminator a little
    lean = _gail(matrix, demos, tmp_path, trainer="lean")
    assert type(lean.gen) is imitate.LearnerSAC
    a, b = ref.gen, lean.gen
    b.set_parameters(a.get_parameters(), exact_match=True)  # LeanSAC's: optimizers fused again
    b.log_ent_coef.data.copy_(a.log_ent_coef.data)
    b.ent_coef_optimizer.load_state_dict(copy.deepcopy(a.ent_coef_optimizer.state_dict()))
    for opt in (b.actor.optimizer, b.critic.optimizer, b.ent_coef_optimizer):
        for group in opt.param_groups:
            group["fused"], group["foreach"] = True, None
    b.critic_target.load_state_dict(a.critic_target.state_dict())
    b.replay_buffer.replay_buffer = copy.deepcopy(a.replay_buffer.replay_buffer)
    b._current_progress_remaining = a._current_progress_remaining
    _perturb(ref)
    lean.trainer._reward_net.load_state_dict(ref.trainer._reward_net.state_dict())
    before = _params(a)
    assert all(torch.equal(before[k], v) for k, v in _params(b).items())

    seen = []  # the rewards the lean update trains on (the real function, recorded)
    relabel = b.batch_rewards
    b.batch_rewards = lambda *args: (seen.append((args, relabel(*args))), seen[-1][1])[1]
    for model in (a, b):
        np.random.seed(7)  # the same batch indices (LeanSAC draws them itself)
        torch.manual_seed(123)  # the same actor noise
        model.train(gradient_steps=1, batch_size=64)
    (obs, acts, next_obs, dones, stored), used = seen[0]
    assert used.shape == (64, 1) and used.dtype == np.float32
    # the current processed GAIL reward of that very batch (imitation's predict_processed), not the stored one
    np.testing.assert_array_equal(used.ravel(), ref.reward(obs, acts, next_obs, dones.ravel()))
    assert not np.allclose(used, stored)
    pa, pb = _params(a), _params(b)
    assert sum(not torch.equal(pa[k], before[k]) for k in pa) > 10
    for k in pa:
        torch.testing.assert_close(pb[k], pa[k], rtol=1e-6, atol=1e-7, msg=k)
    for name in ("actor", "critic"):  # the optimizers' own state advanced: what a checkpoint saves
        sa, sb = (getattr(m, name).optimizer.state_dict()["state"] for m in (a, b))
        for k in sa:
            assert float(sb[k]["step"]) == float(sa[k]["step"])
            torch.testing.assert_close(sb[k]["exp_avg_sq"], sa[k]["exp_avg_sq"], rtol=1e-5, atol=1e-12)


def test_lean_learner_with_sb3s_adam_is_sb3s_learner_bit_for_bit(matrix, demos, tmp_path):
    """The lean GAIL-SAC learner is SB3's learner computed faster: with SB3's per-tensor Adam instead
    of the fused kernel (``trainer="lean-sb3adam"``), four rounds (collection, 300 generator
    updates on relabeled batches, discriminator updates) give the same transitions, generator and
    discriminator, bit for bit. With the fused kernel (the default) they differ only by its
    rounding, which grows from there: the two are the same algorithm, and a learner of one seed is
    another draw of the other's (docs/imitation.md, session 15)."""
    torch.set_num_threads(1)
    runs = {}
    for trainer in ("sb3", "lean-sb3adam", "lean"):
        g = _gail(matrix, demos, tmp_path / trainer, trainer=trainer)
        assert type(g.gen) is (imitate.LearnerSB3SAC if trainer == "sb3" else imitate.LearnerSAC)
        for opt in (g.gen.actor.optimizer, g.gen.critic.optimizer, g.gen.ent_coef_optimizer):
            for group in opt.param_groups:
                assert bool(group["fused"]) is (trainer == "lean")  # lean-sb3adam: SB3's Adam, per tensor
        for _ in range(4):
            g.round()
        runs[trainer] = g
    buf = {k: g.gen.replay_buffer.replay_buffer for k, g in runs.items()}
    assert buf["sb3"].pos == 400 and runs["sb3"].gen._n_updates == runs["lean-sb3adam"].gen._n_updates == 300
    for name in ("observations", "actions"):
        np.testing.assert_array_equal(getattr(buf["lean-sb3adam"], name)[:400], getattr(buf["sb3"], name)[:400],
                                      err_msg=name)
        np.testing.assert_allclose(getattr(buf["lean"], name)[:400], getattr(buf["sb3"], name)[:400],
                                   rtol=0, atol=1e-4, err_msg=name)
    pa, pb = _params(runs["sb3"].gen), _params(runs["lean-sb3adam"].gen)
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    pf = _params(runs["lean"].gen)
    assert any(not torch.equal(pa[k], pf[k]) for k in pa)  # the fused kernel's rounding
    for k in pa:
        torch.testing.assert_close(pf[k], pa[k], rtol=1e-3, atol=1e-4, msg=k)
    da, db = (runs[k].trainer._reward_net.state_dict() for k in ("sb3", "lean-sb3adam"))
    for k in da:
        assert torch.equal(da[k], db[k]), k


@pytest.mark.parametrize("trainer", ["lean", "sb3"])
def test_sac_learner_trains_the_same_without_the_collection_time_reward(matrix, demos, tmp_path, trainer):
    """The reward GAIL gives at collection time is not computed for a SAC generator (its buffer holds
    NaN), since every sampled batch is relabeled: two rounds train generator and discriminator
    exactly as with that reward computed and stored (imitation's own wiring, restored here)."""
    torch.set_num_threads(1)
    runs = {}
    for computed in (False, True):
        g = _gail(matrix, demos, tmp_path / str(computed), trainer=trainer)
        if computed:
            g.trainer.venv_wrapped.reward_fn = imitate.ProcessedReward(g.trainer.reward_train)
        for _ in range(3):
            g.round()
        runs[computed] = g
    stored = {c: g.gen.replay_buffer.replay_buffer.rewards[:g.gen.replay_buffer.replay_buffer.pos]
              for c, g in runs.items()}
    assert stored[False].size == 300 and np.isnan(stored[False]).all()
    assert np.isfinite(stored[True]).all() and np.ptp(stored[True]) > 0
    pa, pb = _params(runs[True].gen), _params(runs[False].gen)
    assert runs[True].gen.num_timesteps == 300 and not torch.equal(pa["log_ent_coef"], torch.zeros(1))
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    da, db = (g.trainer._reward_net.state_dict() for g in (runs[True], runs[False]))
    for k in da:
        assert torch.equal(da[k], db[k]), k


def test_ppo_learner_still_collects_gails_reward(matrix, demos, tmp_path):
    """PPO learns from the rewards its rollouts collect: for it the collection-time reward is GAIL's."""
    cfg = dataclasses.replace(matrix.imitation_for("smoke"), gen_train_timesteps=100)
    g = imitate.build_gail(matrix.algorithm("ppo"), "ppo", matrix.env_spec("1", profile="smoke"), demos, cfg,
                           seed=0, total_timesteps=400, log_dir=tmp_path / "log", trainer="sb3")
    obs, acts, nxt, dones = demos.obs[:5], demos.acts[:5], demos.next_obs[:5], demos.dones[:5]
    got = g.trainer.venv_wrapped.reward_fn(obs, acts, nxt, dones)
    np.testing.assert_array_equal(got, g.trainer.reward_train.predict_processed(obs, acts, nxt, dones))


def test_lean_generator_batches_follow_the_discriminator(matrix, demos, tmp_path):
    """The batch the lean update gathers carries the processed reward of the discriminator of now:
    equal to it (bit for bit), and changed when the discriminator changes."""
    g = _gail(matrix, demos, tmp_path, seed=1, total=200)
    g.round()
    inner = g.gen.replay_buffer.replay_buffer
    assert g.gen.batch_storage() is inner  # the wrapped buffer's arrays, not the (empty) wrapper's own

    def batch():
        np.random.seed(3)
        return g.gen._sample_fast(128)

    first = batch()
    np.random.seed(3)
    plain = inner.sample(128)  # SB3's sample of the same rows, with the stored rewards
    for name in ("observations", "actions", "next_observations", "dones"):
        torch.testing.assert_close(getattr(first, name), getattr(plain, name), rtol=0, atol=0)
    args = [t.numpy() for t in (first.observations, first.actions, first.next_observations)]
    np.testing.assert_array_equal(first.rewards.numpy().ravel(), g.reward(*args, first.dones.numpy().ravel()))
    assert not np.allclose(first.rewards.numpy(), plain.rewards.numpy())  # the stored rewards are stale
    torch.manual_seed(0)
    _perturb(g)
    second = batch()
    assert not np.allclose(first.rewards.numpy(), second.rewards.numpy())
    np.testing.assert_array_equal(second.rewards.numpy().ravel(), g.reward(*args, first.dones.numpy().ravel()))
    # the wrapper's own relabeling (SB3's path) gives the same numbers
    np.random.seed(3)
    np.testing.assert_allclose(g.gen.replay_buffer.sample(128).rewards.numpy(), second.rewards.numpy(), rtol=0,
                               atol=0)


def test_a_round_is_imitations_train_gen_then_the_discriminator(matrix, demos, tmp_path):
    """``GailLearner.round`` trains its generator through imitation's public ``train_gen`` (the episode
    callback riding in ``gen_callback``); the lockstep learners, whose generators step together, do the
    same round by hand: ``learn`` with both callbacks, then ``train_discriminator``. Both give the same
    bits, the episodes are reported, and ``gen_callback`` is left as it was."""
    seen = {"round": [], "by hand": []}
    a = _gail(matrix, demos, tmp_path, seed=3, total=400, per_round=200)
    own = a.trainer.gen_callback
    stats_a = [a.round(lambda step, vals: seen["round"].append(step)) for _ in range(2)]
    assert a.trainer.gen_callback is own
    b = _gail(matrix, demos, tmp_path / "b", seed=3, total=400, per_round=200)
    stats_b = []
    for _ in range(2):
        cb = imitate._TrueRewardCallback(lambda step, vals: seen["by hand"].append(step))
        b.gen.learn(total_timesteps=b.trainer.gen_train_timesteps, reset_num_timesteps=False,
                    callback=[c for c in (b.trainer.gen_callback, cb) if c is not None])
        stats_b.append(b.train_discriminator())
    assert stats_a == stats_b and seen["round"] == seen["by hand"] and seen["round"]
    pa, pb = _params(a.gen), _params(b.gen)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert all(torch.equal(x, y) for x, y in zip(a.trainer.reward_train.state_dict().values(),
                                                  b.trainer.reward_train.state_dict().values()))
    assert a.trainer._global_step == b.trainer._global_step == 2


def test_trainer_is_checked(matrix, demos, tmp_path):
    with pytest.raises(ValueError, match="trains with lean, lean-sb3adam, sb3, not 'lockstep'"):
        _gail(matrix, demos, tmp_path, trainer="lockstep")


# ------------------------------------------------------------------------------------ lockstep
# per learner: 5 rounds of 40 generator steps, the first 100 steps without updates, so 100 updates (the
# shorter learner: 60). Kept short as test_lockstep keeps experts short: over hundreds of updates the
# last-bit differences of the batched products grow as any perturbation of RL training does (experts
# of experiment 2 after 300 updates, LockstepSAC N = 1 against LeanSAC: 6e-6 to 0.1 by seed)
T, ROUND = 200, 40


@pytest.fixture(scope="module", params=["lean", "lean-sb3adam"])
def generator(request):
    """The single learners' generator: ``lean`` (fused Adam), whose models ``lockstep`` stacks, or
    ``lean-sb3adam`` (SB3's per-tensor Adam), whose models ``lockstep-sb3adam`` stacks."""
    return request.param


@pytest.fixture(scope="module")
def learners_alone(matrix, demos, tmp_path_factory, generator):
    """Three single lean learners: exp 1 seeds 0 and 1, exp 2 seed 2 with one round less (so the last
    round of the lockstep run trains two of its three)."""
    d = tmp_path_factory.mktemp("alone")
    out = []
    for seed, exp, total in ((0, "1", T), (1, "1", T), (2, "2", T - ROUND)):
        g = _gail(matrix, demos, d, seed=seed, exp=exp, total=total, per_round=ROUND, trainer=generator)
        stats = []
        while g.gen.num_timesteps + ROUND <= total:
            stats.append(g.round())
        out.append((g, stats))
    return out


@pytest.fixture(scope="module")
def learners_lockstep(matrix, demos, tmp_path_factory, generator):
    d = tmp_path_factory.mktemp("lockstep")
    gs, rngs, totals = [], [], []
    for seed, exp, total in ((0, "1", T), (1, "1", T), (2, "2", T - ROUND)):
        gs.append(_gail(matrix, demos, d, seed=seed, exp=exp, total=total, per_round=ROUND, trainer=generator))
        rngs.append(capture_rng())  # the streams the single learner goes on drawing from
        totals.append(total)
    stats: dict[int, list] = {i: [] for i in range(3)}
    episodes: dict[int, list] = {i: [] for i in range(3)}
    lock = LockstepGAIL(gs, totals, rngs)
    assert lock.lock.per_tensor == (generator == "lean-sb3adam")  # the Adam the models' optimizers are
    lock.learn(
        on_episode=[lambda step, vals, i=i: episodes[i].append(step) for i in range(3)],
        on_round=lambda i, step, st: stats[i].append((step, st)))
    return gs, stats, episodes


def test_lockstep_learners_equal_single_learners(learners_alone, learners_lockstep, generator):
    """Lockstep learners of ``lean`` generators (``lockstep``) or of ``lean-sb3adam`` ones
    (``lockstep-sb3adam``) equal the single learners of that generator; their Adam stays the single
    run's (fused or SB3's per-tensor), moments and step counts included."""
    gs, stats, _ = learners_lockstep
    for i, ((alone, alone_stats), g) in enumerate(zip(learners_alone, gs)):
        assert g.gen.num_timesteps == alone.gen.num_timesteps and g.gen._n_updates == alone.gen._n_updates > 0
        assert [s for s, _ in stats[i]] == [ROUND * (k + 1) for k in range(len(alone_stats))]
        a, b = _params(alone.gen), _params(g.gen)
        for k in a:  # the batched products round differently in the last bit (measured: <= 6.2e-7)
            torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-5, msg=k)
        for pa, pb in zip(alone.trainer._reward_net.state_dict().values(), g.trainer._reward_net.state_dict().values()):
            torch.testing.assert_close(pb, pa, rtol=1e-5, atol=1e-6)  # the discriminators too
        for (_, got), want in zip(stats[i], alone_stats):  # its discriminator saw the same batches
            assert got.keys() == want.keys()
            for k in want:
                assert got[k] == pytest.approx(want[k], rel=1e-4, abs=1e-5), k
        ra, rb = alone.gen.replay_buffer.replay_buffer, g.gen.replay_buffer.replay_buffer
        n = ra.pos
        assert rb.pos == n
        np.testing.assert_allclose(rb.observations[:n], ra.observations[:n], atol=1e-4)
        np.testing.assert_array_equal(rb.dones[:n], ra.dones[:n])
        for oa, ob in ((alone.gen.actor.optimizer, g.gen.actor.optimizer),
                       (alone.gen.critic.optimizer, g.gen.critic.optimizer)):
            assert bool(ob.param_groups[0]["fused"]) == bool(oa.param_groups[0]["fused"]) == (generator == "lean")
            sa, sb = oa.state_dict()["state"], ob.state_dict()["state"]
            assert sa.keys() == sb.keys() and all(sb[k]["step"] == sa[k]["step"] for k in sa)
            for k in sa:
                torch.testing.assert_close(sb[k]["exp_avg_sq"], sa[k]["exp_avg_sq"], rtol=1e-4, atol=1e-9)
    a, b = (_params(g.gen) for g in gs[:2])
    assert not torch.equal(a["actor.mu.weight"], b["actor.mu.weight"])  # different seeds differ


def test_lockstep_learner_reports_episodes_and_saves_an_ordinary_zip(learners_lockstep, tmp_path):
    gs, _, episodes = learners_lockstep
    assert all(steps == sorted(steps) for steps in episodes.values())
    assert sum(len(v) for v in episodes.values()) >= 1  # smoke episodes: at most 200 steps
    g = gs[0]
    g.gen.save(tmp_path / "m.zip")
    plain = SAC.load(tmp_path / "m.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(6, g.gen.observation_space.shape[0])).astype(np.float32)
    np.testing.assert_array_equal(plain.predict(obs, deterministic=True)[0], g.gen.predict(obs, deterministic=True)[0])


def test_run_streams_swaps_the_global_generators():
    rng = RunRNG.from_seed(5)
    torch.manual_seed(1)
    np.random.seed(1)
    outer = (torch.rand(3), np.random.rand(3))
    torch.manual_seed(1)
    np.random.seed(1)
    with run_streams(rng):
        inside = (torch.rand(2), np.random.rand(2))
    again = (torch.rand(3), np.random.rand(3))  # the process's own streams, untouched
    torch.testing.assert_close(again[0], outer[0])
    np.testing.assert_array_equal(again[1], outer[1])
    ref = RunRNG.from_seed(5)
    torch.testing.assert_close(inside[0], torch.rand(2, generator=ref.torch))
    np.testing.assert_array_equal(inside[1], ref.numpy.rand(2))
    # and the run's streams went on from where the block left them
    torch.testing.assert_close(torch.rand(1, generator=rng.torch), torch.rand(1, generator=ref.torch))


def test_lockstep_refuses_other_generators(matrix, demos, tmp_path):
    sb3 = _gail(matrix, demos, tmp_path, trainer="sb3")
    with pytest.raises(ValueError, match="LearnerSAC"):
        LockstepGAIL([sb3], [400], [capture_rng()])
    a, b = _gail(matrix, demos, tmp_path, seed=1), _gail(matrix, demos, tmp_path, seed=2, per_round=200)
    with pytest.raises(ValueError, match="gen_train_timesteps"):
        LockstepGAIL([a, b], [400, 400], [capture_rng(), capture_rng()])


# ------------------------------------------------------------------------------------ recorded runs
def test_cli_default_is_lean_sb3adam_lean_and_sb3_keep_their_identities(results, matrix):
    """``capctl imitate`` with no --trainer trains the GAIL-SAC generator as ``lean-sb3adam`` (issue 19:
    SB3's learner bit for bit, on the lean update), and says so in its config; ``--trainer lean`` (the
    default before, fused Adam) and ``--trainer sb3`` are other configs whose identities are the ones
    recorded before (``tests/test_identity.py`` pins them too)."""
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--no-evaluate")
    assert r.exit_code == 0, r.output
    con = _db(results)
    default = con.execute("select * from runs where kind='learner' order by id desc").fetchone()
    cfg = json.loads(default["config"])
    assert default["status"] == "finished" and cfg["trainer"] == "lean-sb3adam"
    (path,) = con.execute("select path from artifacts where run_id=? and kind='model'", (default["id"],)).fetchone()
    assert SAC.load(results / path, device="cpu").actor.optimizer.param_groups[0]["fused"] is False
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--no-evaluate")
    assert r.exit_code == 0 and "already trained" in r.output
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--trainer", "lean", "--no-evaluate")
    assert r.exit_code == 0 and "finished" in r.output, r.output  # the fused lean generator: another config
    lean = con.execute("select * from runs where kind='learner' order by id desc").fetchone()
    assert json.loads(lean["config"])["trainer"] == "lean" and lean["id"] != default["id"]
    (path,) = con.execute("select path from artifacts where run_id=? and kind='model'", (lean["id"],)).fetchone()
    assert SAC.load(results / path, device="cpu").actor.optimizer.param_groups[0]["fused"] is True
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--trainer", "sb3", "--no-evaluate")
    assert r.exit_code == 0 and "finished" in r.output, r.output  # SB3's own generator: a third config
    sb3 = con.execute("select * from runs where kind='learner' order by id desc").fetchone()
    assert "trainer" not in json.loads(sb3["config"])
    # the SB3 learner's config is exactly the one recorded before the lean generator (no trainer key):
    # the lean configs are it plus "trainer", so SB3 learners recorded earlier keep their identity
    assert {k: v for k, v in cfg.items() if k != "trainer"} == json.loads(sb3["config"])
    store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    kw = dict(exp="1", method="gail", learner="sac", expert_buffer=None, seed=0, profile="smoke", timesteps=None,
              rollout_run=None)
    assert repo.config_hash(pipeline.learner_config(store, matrix, **kw, trainer="sb3")[0]) == sb3["config_hash"]
    assert repo.config_hash(pipeline.learner_config(store, matrix, **kw, trainer="lean")[0]) == lean["config_hash"]
    assert repo.config_hash(pipeline.learner_config(store, matrix, **kw)[0]) == default["config_hash"]
    for method, learner in (("gail", "ppo"), ("bc", "sac")):  # no generator choice: no trainer recorded
        c, _ = pipeline.learner_config(store, matrix, **{**kw, "method": method, "learner": learner})
        assert "trainer" not in c
    store.dispose()


def test_cli_lean_sb3adam_is_its_own_identity_with_sb3s_adam_kept_on_resume(results, matrix, demos, tmp_path):
    """``--trainer lean-sb3adam``: the lean update with SB3's per-tensor Adam, recorded as its own
    trainer (lean's config but for it), its zip an ordinary SB3 SAC whose optimizers are SB3's, and a
    generator loaded from it (as a resume does) keeps SB3's Adam where the lean one is fused again."""
    # seed 1: the default (lean-sb3adam) learner of seed 0 is the previous test's
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--seed", "1", "--trainer", "lean-sb3adam",
             "--no-evaluate")
    assert r.exit_code == 0 and "finished" in r.output, r.output
    con = _db(results)
    run = con.execute("select * from runs where kind='learner' order by id desc").fetchone()
    cfg = json.loads(run["config"])
    assert cfg["trainer"] == "lean-sb3adam"
    store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    kw = dict(exp="1", method="gail", learner="sac", expert_buffer=None, seed=1, profile="smoke", timesteps=None,
              rollout_run=None)
    lean_cfg = pipeline.learner_config(store, matrix, **kw, trainer="lean")[0]
    store.dispose()
    assert {**lean_cfg, "trainer": "lean-sb3adam"} == cfg and repo.config_hash(lean_cfg) != run["config_hash"]
    (path,) = con.execute("select path from artifacts where run_id=? and kind='model'", (run["id"],)).fetchone()
    loaded = SAC.load(results / path, device="cpu")
    assert loaded.actor.optimizer.param_groups[0]["fused"] is False and loaded.num_timesteps == cfg["total_timesteps"]
    for trainer, fused in (("lean-sb3adam", False), ("lean", True)):
        g = _gail(matrix, demos, tmp_path, trainer=trainer)
        g.load_generator(results / path, 200)
        for opt in (g.gen.actor.optimizer, g.gen.critic.optimizer, g.gen.ent_coef_optimizer):
            assert bool(opt.param_groups[0]["fused"]) is fused, trainer


# 30 s: slow; the default suite keeps the unit check (test_lean_learner_with_sb3s_adam_is_sb3s_learner_bit_for_bit)
@pytest.mark.slow
def test_lean_sb3adam_and_sb3_learners_save_identical_checkpoints(results):
    """Through the whole pipeline (CLI, checkpoints, zips): a ``lean-sb3adam`` learner and an SB3
    learner of one seed save the same weights at every checkpoint (``studies/same_computation.py``,
    the check behind docs/imitation.md's session 17), and the fused lean learner does not."""
    ids = {}
    for trainer in ("sb3", "lean-sb3adam", "lean"):
        r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--seed", "5", "--timesteps", "800",
                 "--trainer", trainer, "--no-evaluate")
        assert r.exit_code == 0, r.output
        ids[trainer] = _db(results).execute("select max(id) from runs where kind='learner'").fetchone()[0]

    def study(a, b):
        out = subprocess.run([sys.executable, str(ROOT / "studies" / "same_computation.py"), "--results", str(results),
                              str(ids[a]), str(ids[b])], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr
        return [line for line in out.stdout.splitlines() if line.startswith("| ") and line[2].isdigit()]

    same = study("sb3", "lean-sb3adam")
    assert len(same) >= 2 and all(line.endswith("| identical |") for line in same), same
    assert all(line.endswith("| differ |") for line in study("sb3", "lean")), "the fused kernel rounds otherwise"


@pytest.mark.parametrize(("args", "msg"), [
    (["--trainer", "fast"], "unknown trainer 'fast'"),
    (["--learner", "ppo", "--trainer", "lean", "--timesteps", "2048"], "GAIL-PPO trains with SB3's own PPO"),
    (["--method", "bc", "--trainer", "sb3"], "BC trains with imitation's BC"),
    (["--exp", "1,2"], "only with --lockstep"),
    (["--lockstep", "--trainer", "lean"], "--lockstep trains with its own trainer: lockstep"),
    (["--lockstep", "--learner", "ppo"], "GAIL-SAC learners"),
    (["--exp", "1,2", "--lockstep", "--rollout", "2"], "give one --exp"),
    (["--seeds", "0,0", "--lockstep"], "repeated item"),
])
def test_cli_bad_trainer_input_exits_2_writing_nothing(results, args, msg):
    con = _db(results)
    n = con.execute("select count(*) from runs").fetchone()[0]
    full = ["--exp", "1", *args] if "--exp" not in args else args
    r = _cli(results, "imitate", "--profile", "smoke", "--no-evaluate", *full)
    assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output, r.output
    assert con.execute("select count(*) from runs").fetchone()[0] == n


def test_cli_lockstep_records_each_learner(results):
    args = ["imitate", "--exp", "1", "--seeds", "3,4", "--lockstep", "--profile", "smoke", "--timesteps", "400"]
    r = _cli(results, *args, "--no-evaluate")
    assert r.exit_code == 0, r.output
    assert r.output.count("finished at") == 2 and "per run" in r.output
    con = _db(results)
    rows = con.execute("select * from runs where kind='learner' and json_extract(config, '$.trainer') = 'lockstep' "
                       "order by id").fetchall()
    assert [(x["seed"], x["status"], x["timesteps_done"]) for x in rows] == [(3, "finished", 400), (4, "finished", 400)]
    for x in rows:
        kinds = [k for (k,) in con.execute("select kind from artifacts where run_id=?", (x["id"],))]
        assert {"checkpoint", "discriminator", "replay_buffer", "model"} <= set(kinds)
        names = {n for (n,) in con.execute("select distinct name from metrics where run_id=?", (x["id"],))}
        assert {"train/true_episode_reward", "disc/disc_loss", "disc/disc_acc"} <= names
        steps = [s for (s,) in con.execute("select step from metrics where run_id=? and name='disc/disc_loss' "
                                           "order by id", (x["id"],))]
        assert steps == [200, 400]  # one row per round
        peers = [v for (v,) in con.execute("select value from metrics where run_id=? and name='clock/peers' "
                                           "order by id", (x["id"],))]
        assert peers and set(peers) == {2.0}  # two learners in one process: each a half of its core
    again = _cli(results, *args)  # trains nothing; evaluates both learners as any learner evaluates
    assert again.exit_code == 0 and again.output.count("already trained") == 2, again.output
    for x in rows:
        ev = con.execute("select status from runs where kind='evaluation' and parent_run_id=?", (x["id"],)).fetchone()
        assert ev is not None and ev[0] == "finished"


@pytest.mark.parametrize(("trainer", "seeds", "learner_lockstep"),
                         [("lockstep", (7, 8), None), ("lockstep-sb3adam", (9, 10), None),
                          ("lockstep-sb3adam", (11, 12), 1)])
def test_queue_groups_ready_learner_jobs_in_lockstep(results, trainer, seeds, learner_lockstep):
    """Ready learner jobs of one lockstep trainer train as one lockstep call: ``lockstep`` (fused Adam)
    or ``lockstep-sb3adam`` (SB3's per-tensor Adam, kept in the zips it saves), never the two together;
    under ``learner_lockstep=1`` (``capctl run --lockstep 3 --learner-lockstep 1``) each alone, as the
    same runs (a lockstep group of one)."""
    store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    (rid,) = _db(results).execute("select id from runs where kind='rollout'").fetchone()
    ro, _ = queue.add_job(store, "rollout", "1", "rollout exp 1", {"exp": "1", "seed": 90}, done_run=rid)
    jobs = []
    for seed in seeds:
        spec = {"exp": "1", "method": "gail", "learner": "sac", "expert_buffer": None, "seed": seed,
                "profile": "smoke", "trainer": trainer}
        jobs.append(queue.add_job(store, "imitate", "1", f"gail-sac exp 1 seed {seed}", spec, deps=[ro])[0])
    other = {**spec, "trainer": {"lockstep": "lockstep-sb3adam"}.get(trainer, "lockstep")}
    other_job, _ = queue.add_job(store, "imitate", "1", "the other lockstep trainer's", other, deps=[ro])
    expert_job, _ = queue.add_job(store, "expert", "1", "expert", {"exp": "1", "algo": "sac", "reward": None,
                                                                   "seed": 0, "profile": "smoke"})
    by_id = {j.id: j for j in queue.jobs(store)}
    assert queue._lockstep_key(by_id[jobs[0]]) == queue._lockstep_key(by_id[jobs[1]]) is not None
    assert queue._lockstep_key(by_id[jobs[0]]) != queue._lockstep_key(by_id[expert_job])
    assert queue._lockstep_key(by_id[expert_job]) is None  # queued with its default trainer (lean): alone
    assert None is not queue._lockstep_key(by_id[other_job]) != queue._lockstep_key(by_id[jobs[0]])
    queue.dequeue(store, load_matrix(), job_ids=[other_job])
    events = []
    queue.work(store, load_matrix(), worker="t", poll_s=0.05, lockstep=3, learner_lockstep=learner_lockstep,
               on_event=lambda what, job, detail: events.append((what, job.id, detail)))
    group = "lockstep x2" if learner_lockstep is None else ""
    assert ("start", jobs[0], group) in events and ("start", jobs[1], group) in events, events
    done = {j.id: j for j in queue.jobs(store)}
    assert all(done[j].status == "done" for j in jobs)
    for j in jobs:
        run = repo.get_run(store, done[j].run_id)
        assert run.config["trainer"] == trainer and run.status == "finished" and run.parent_run_id == rid
        (model,) = repo.artifacts_of(store, run.id, "model")
        gen = SAC.load(repo.verified_artifact_path(store, model), device="cpu")
        assert all(bool(opt.param_groups[0]["fused"]) == (trainer == "lockstep")
                   for opt in (gen.actor.optimizer, gen.critic.optimizer, gen.ent_coef_optimizer))
    store.dispose()


def test_cli_lockstep_sb3adam_alone_and_with_lockstep(results):
    """``capctl imitate --trainer lockstep-sb3adam`` trains a lockstep group of one, and ``--lockstep
    --trainer lockstep-sb3adam`` several: that trainer's identity, SB3's Adam in the zips."""
    for args in (["--exp", "1", "--seed", "5"], ["--exp", "1", "--seeds", "13,14", "--lockstep"]):
        r = _cli(results, "imitate", *args, "--trainer", "lockstep-sb3adam", "--profile", "smoke",
                 "--timesteps", "400", "--no-evaluate")
        assert r.exit_code == 0 and "finished" in r.output, r.output
    rows = _db(results).execute("select seed, status from runs where kind='learner' and "
                                "json_extract(config, '$.trainer') = 'lockstep-sb3adam' order by seed").fetchall()
    assert [tuple(x) for x in rows if x[0] in (5, 13, 14)] == [(5, "finished"), (13, "finished"), (14, "finished")]


def test_queued_lean_sb3adam_learner_trains_with_sb3s_adam(results, matrix):
    """A learner job queued with ``--learner-trainer lean-sb3adam`` (the spec ``queue.expand`` writes,
    tests/test_queue.py) is trained by a worker as ``capctl imitate --trainer lean-sb3adam`` trains it:
    that trainer's identity, its zip's optimizers SB3's per-tensor Adam, never grouped in lockstep."""
    store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    (rid,) = _db(results).execute("select id from runs where kind='rollout'").fetchone()
    ro, _ = queue.add_job(store, "rollout", "1", "rollout exp 1", {"exp": "1", "seed": 91}, done_run=rid)
    spec = {"exp": "1", "method": "gail", "learner": "sac", "expert_buffer": None, "seed": 12, "profile": "smoke",
            "trainer": "lean-sb3adam"}
    jid, _ = queue.add_job(store, "imitate", "1", "gail-sac exp 1 seed 12 (lean-sb3adam)", spec, deps=[ro])
    assert queue._lockstep_key(next(j for j in queue.jobs(store) if j.id == jid)) is None
    queue.work(store, matrix, worker="t", poll_s=0.05, lockstep=3)
    job = next(j for j in queue.jobs(store) if j.id == jid)
    run = repo.get_run(store, job.run_id)
    assert job.status == "done" and run.status == "finished" and run.config["trainer"] == "lean-sb3adam"
    cfg, _ = pipeline.learner_config(store, matrix, exp="1", method="gail", learner="sac", expert_buffer=None,
                                     seed=12, profile="smoke", timesteps=None, rollout_run=rid, trainer="lean-sb3adam")
    assert repo.config_hash(cfg) == run.config_hash
    (model,) = repo.artifacts_of(store, run.id, "model")
    gen = SAC.load(repo.verified_artifact_path(store, model), device="cpu")
    assert all(opt.param_groups[0]["fused"] is False
               for opt in (gen.actor.optimizer, gen.critic.optimizer, gen.ent_coef_optimizer))
    store.dispose()


@pytest.mark.parametrize("trainer", ["lean-sb3adam", "lean", "sb3"])
def test_a_loaded_checkpoint_is_the_generator_that_saved_it(matrix, demos, tmp_path, trainer):
    """What a resume loads into a freshly built learner (``GailLearner.load_generator``) is the saved
    generator: networks, optimizer moments, the tuned entropy coefficient (a torch variable of the
    zip, which SB3's ``set_parameters`` alone leaves at the fresh model's 1.0) and the update count;
    the entropy coefficient's optimizer still steps the model's own tensor."""
    torch.set_num_threads(1)
    g = _gail(matrix, demos, tmp_path, seed=0, trainer=trainer, per_round=200)
    g.round()
    g.round()
    path = tmp_path / f"gen-{trainer}.zip"
    g.gen.save(path)
    h = _gail(matrix, demos, tmp_path, seed=1, trainer=trainer, per_round=200)
    assert float(h.gen.log_ent_coef) == 0.0 != float(g.gen.log_ent_coef)  # the saved one has moved
    h.load_generator(path, 400)
    want, got = _params(g.gen), _params(h.gen)
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    assert h.gen.num_timesteps == 400 and h.gen._n_updates == g.gen._n_updates == 300
    assert h.gen.ent_coef_optimizer.param_groups[0]["params"][0] is h.gen.log_ent_coef
    for a, b in ((g.gen.ent_coef_optimizer, h.gen.ent_coef_optimizer),
                 (g.gen.critic.optimizer, h.gen.critic.optimizer)):
        sa, sb = a.state_dict()["state"], b.state_dict()["state"]
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"]) for k in sa)


@pytest.mark.slow  # ~35 s on the 2-core machine with a training on the other core
def test_killed_learner_resumes_with_the_default_generator(results):
    """SIGKILL a learner of the default generator (``lean-sb3adam``: SB3's Adam on flat buffers, laid
    out afresh from the loaded optimizer state) after a checkpoint; ``--resume`` goes on from it
    (same run, unbroken curve)."""
    from recovery import capctl, kill_when

    args = ["imitate", "--exp", "1", "--profile", "smoke", "--seed", "11", "--timesteps", "1200", "--no-evaluate"]
    proc = capctl(results, *args)

    def checkpoints() -> list[int]:  # a checkpoint's last file is its replay buffer
        try:
            con = sqlite3.connect(results / "capctl.db", timeout=1)
            got = [s for (s,) in con.execute("select a.step from artifacts a join runs r on r.id = a.run_id where "
                                             "a.kind='replay_buffer' and r.seed=11 and r.kind='learner'")]
            con.close()
            return got
        except sqlite3.OperationalError:
            return []

    kill_when(proc, checkpoints, "a checkpoint", timeout=120)
    con = _db(results)
    run = con.execute("select * from runs where kind='learner' and seed=11").fetchone()
    assert run["status"] == "running" and json.loads(run["config"])["trainer"] == "lean-sb3adam"
    ckpt = max(checkpoints())
    assert ckpt < 1200, "the learner finished before it was killed"
    r = _cli(results, *args, "--resume")
    assert r.exit_code == 0, r.output
    assert f"learner run {run['id']} finished" in r.output
    rows = con.execute("select id, status, timesteps_done from runs where kind='learner' and seed=11").fetchall()
    assert [tuple(x) for x in rows] == [(run["id"], "finished", 1200)]
    steps = [s for (s,) in con.execute("select step from metrics where run_id=? and name='disc/disc_loss' order by id",
                                       (run["id"],))]
    assert steps == list(range(200, 1201, 200))  # every round once: the killed rounds after the checkpoint redone
    (path,) = con.execute("select path from artifacts where run_id=? and kind='model'", (run["id"],)).fetchone()
    assert SAC.load(results / path, device="cpu").num_timesteps == 1200


@pytest.mark.slow  # ~60 s on the 2-core machine with a training on the other core
def test_killed_lockstep_sb3adam_learners_resume_from_their_checkpoints(results):
    """SIGKILL a ``lockstep-sb3adam`` pair (phase 3's learners, three to a process, outlast a working
    session) after both checkpointed; ``--resume`` goes on from the checkpoints: the same runs, every
    round once, and SB3's Adam moments carried on (each optimizer's step count is the run's number of
    updates: moments laid out afresh from zero would count only the updates after the resume)."""
    from recovery import capctl, kill_when

    args = ["imitate", "--exp", "1", "--profile", "smoke", "--seeds", "31,32", "--lockstep", "--trainer",
            "lockstep-sb3adam", "--timesteps", "1200", "--no-evaluate"]
    proc = capctl(results, *args)

    def checkpoints() -> dict[int, int]:  # seed -> its newest checkpoint's step (a replay buffer is saved last)
        try:
            con = sqlite3.connect(results / "capctl.db", timeout=1)
            got = dict(con.execute("select r.seed, max(a.step) from artifacts a join runs r on r.id = a.run_id "
                                   "where a.kind='replay_buffer' and r.seed in (31, 32) and r.kind='learner' "
                                   "group by r.seed").fetchall())
            con.close()
            return got
        except sqlite3.OperationalError:
            return {}

    kill_when(proc, lambda: len(checkpoints()) == 2, "a checkpoint of both learners")
    con = _db(results)
    before = con.execute("select id, seed, status, config from runs where kind='learner' and seed in (31, 32) "
                         "order by seed").fetchall()
    assert [(x["seed"], x["status"], json.loads(x["config"])["trainer"]) for x in before] == [
        (31, "running", "lockstep-sb3adam"), (32, "running", "lockstep-sb3adam")]
    at_kill = checkpoints()
    assert max(at_kill.values()) < 1200, "the learners finished before they were killed"
    r = _cli(results, *args, "--resume")
    assert r.exit_code == 0, r.output
    rows = con.execute("select id, status, timesteps_done from runs where kind='learner' and seed in (31, 32) "
                       "order by seed").fetchall()
    assert [tuple(x) for x in rows] == [(x["id"], "finished", 1200) for x in before]
    for x in before:
        steps = [s for (s,) in con.execute("select step from metrics where run_id=? and name='disc/disc_loss' "
                                           "order by id", (x["id"],))]
        assert steps == list(range(200, 1201, 200))  # every round once: the killed rounds after the checkpoint redone
        resumed = [s for (s,) in con.execute("select step from metrics where run_id=? and name='resume/from_step'",
                                             (x["id"],))]
        assert resumed == [at_kill[x["seed"]]]  # the resume is on the record, at the step it went on from
        (path,) = con.execute("select path from artifacts where run_id=? and kind='model'", (x["id"],)).fetchone()
        gen = SAC.load(results / path, device="cpu")
        assert gen.num_timesteps == 1200 and gen._n_updates == 1200 - gen.learning_starts
        for opt in (gen.actor.optimizer, gen.critic.optimizer, gen.ent_coef_optimizer):
            assert opt.param_groups[0]["fused"] is False  # SB3's per-tensor Adam, kept through the resume
            assert {float(s["step"]) for s in opt.state.values()} == {float(gen._n_updates)}
