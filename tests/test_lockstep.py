"""Lockstep SAC: N runs in one process give what each run gives alone, and are recorded as runs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from typer.testing import CliRunner

from capctl.agents import experts
from capctl.agents.lockstep import LockstepSAC, capture_rng, compatible
from capctl.cli import app
from capctl.config import load_matrix

T = 140  # env steps per run: 100 random, 40 updates


@pytest.fixture(scope="module")
def matrix():
    return load_matrix()


def _build(matrix, seed: int, exp: str = "1", **algo_kw):
    import dataclasses

    spec = matrix.env_spec(exp, profile="smoke")
    algo = dataclasses.replace(matrix.algorithm("sac"), **algo_kw)
    return experts.build_model(algo, experts.make_env(spec), seed, buffer_size=5000, learning_starts=100,
                               trainer="lean")


def _params(model) -> dict[str, torch.Tensor]:
    out = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    out["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return out


@pytest.fixture(scope="module")
def singles(matrix):
    """Lean single runs: exp 1 seeds 0 and 1 for T steps, exp 2 seed 2 for T - 20 steps (so the last 20
    steps of the lockstep run train two of its three runs)."""
    out = []
    for seed, exp, total in ((0, "1", T), (1, "1", T), (2, "2", T - 20)):
        m = _build(matrix, seed, exp)
        experts.train(m, total)
        out.append(m)
    return out


@pytest.fixture(scope="module")
def lockstep(matrix):
    models, rngs = [], []
    for seed, exp in ((0, "1"), (1, "1"), (2, "2")):
        models.append(_build(matrix, seed, exp))
        rngs.append(capture_rng())  # the streams the single run goes on drawing from
    before = [_params(m) for m in models]
    lock = LockstepSAC(models, [T, T, T - 20], rngs)
    lock.learn()
    return lock, before


def test_lockstep_runs_equal_single_runs(singles, lockstep):
    lock, before = lockstep
    for single, run, b in zip(singles, lock.models, before):
        assert run.num_timesteps == single.num_timesteps and run._n_updates == single._n_updates > 0
        a, c = _params(single), _params(run)
        assert any(not torch.equal(c[k], b[k]) for k in c)  # it trained
        assert not torch.equal(c["log_ent_coef"], b["log_ent_coef"])  # the entropy coefficient adapts
        for k in a:  # batched products round differently in the last bit (one update: <= 1e-7, the test
            # below); training's chaos amplifies that over many updates (measured here: <= 9.4e-7 after
            # 40 updates), so the run is kept short
            torch.testing.assert_close(c[k], a[k], rtol=1e-5, atol=1e-5, msg=k)
        n = single.replay_buffer.pos
        np.testing.assert_allclose(run.replay_buffer.observations[:n], single.replay_buffer.observations[:n],
                                   atol=1e-4)
        # and the Adam moments went back into the model's own optimizers
        sa, ra = single.actor.optimizer.state_dict(), run.actor.optimizer.state_dict()
        for k in sa["state"]:
            assert float(ra["state"][k]["step"]) == float(sa["state"][k]["step"])
            torch.testing.assert_close(ra["state"][k]["exp_avg_sq"], sa["state"][k]["exp_avg_sq"],
                                       rtol=1e-3, atol=1e-9)


def test_one_update_equals_lean_for_every_run(matrix):
    """From the same parameters, optimizer states, batch and noise: each run's update is LeanSAC's."""
    import copy

    from capctl.agents.lockstep import RunRNG

    leans = [_build(matrix, s, e) for s, e in ((0, "1"), (1, "2"), (2, "8"))]
    for m in leans:
        experts.train(m, 250)
    twins = [copy.deepcopy(m) for m in leans]
    rngs = []
    for k in range(len(twins)):  # the same batch indices and actor noise as the lean run draws below
        g = torch.Generator()
        g.manual_seed(100 + k)
        rngs.append(RunRNG(g, np.random.RandomState(200 + k)))
    before = [_params(m) for m in leans]
    lock = LockstepSAC(twins, [250] * 3, rngs)
    for k, m in enumerate(leans):
        torch.manual_seed(100 + k)
        np.random.seed(200 + k)
        m.train(gradient_steps=1, batch_size=64)
    lock._train([0, 1, 2])
    lock.sync()
    for a, b, b0 in zip(leans, twins, before):
        pa, pb = _params(a), _params(b)
        assert sum(not torch.equal(pa[k], b0[k]) for k in pa) > 10
        for k in pa:
            torch.testing.assert_close(pb[k], pa[k], rtol=1e-6, atol=1e-7, msg=k)
        assert b.actor.optimizer.state_dict()["state"][0]["step"] == a.actor.optimizer.state_dict()["state"][0]["step"]


def test_different_seeds_differ(lockstep):
    a, b = (_params(m) for m in lockstep[0].models[:2])
    assert not torch.equal(a["actor.mu.weight"], b["actor.mu.weight"])


def test_lockstep_model_is_an_ordinary_sb3_model(lockstep, tmp_path):
    lock, _ = lockstep
    m = lock.models[0]
    m.save(tmp_path / "m.zip")
    plain = SAC.load(tmp_path / "m.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(6, m.observation_space.shape[0])).astype(np.float32)
    want = plain.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(m.predict(obs, deterministic=True)[0], want)
    # the stacked actor computes the same deterministic action
    with torch.no_grad():
        latent = lock.actor.forward(torch.as_tensor(obs)[None].expand(len(lock.models), -1, -1).contiguous(),
                                    0, lock.n_latent)
        mean = lock.actor.forward(latent, lock.n_latent, lock.n_latent + 1, relu_last=False)
    np.testing.assert_allclose(np.tanh(mean[0].numpy()), want, atol=1e-6)


def test_incompatible_models_are_refused(matrix):
    a, b = _build(matrix, 0), _build(matrix, 1, net_arch=(64, 64))
    with pytest.raises(ValueError, match="share network shapes"):
        compatible([a, b])
    c = _build(matrix, 2, batch_size=32)
    with pytest.raises(ValueError, match="batch size"):
        compatible([a, c])
    d = _build(matrix, 3)  # the actions of all runs are rescaled at once: one action space
    d.action_space = gym.spaces.Box(-2.0, 2.0, d.action_space.shape, np.float32)
    with pytest.raises(ValueError, match="action space"):
        compatible([a, d])


def test_cli_lockstep_records_each_run(tmp_path, monkeypatch):
    from capctl.store import repo
    from capctl.store.db import Store

    db = tmp_path / "results" / "capctl.db"
    monkeypatch.setenv("CAPCTL_DB", f"sqlite:///{db}")
    monkeypatch.setenv("CAPCTL_RESULTS", str(db.parent))  # the artifacts too (default: next to the matrix)
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["train", "expert", "--exp", "1,2", "--seeds", "0,1", "--lockstep",
                                 "--profile", "smoke", "--timesteps", "300"])
    assert r.exit_code == 0, r.output
    st = Store(f"sqlite:///{db}")
    runs = repo.list_runs(st, kind="expert")
    assert len(runs) == 4 and {x.status for x in runs} == {"finished"}
    assert {(x.config["experiment"], x.seed) for x in runs} == {("1", 0), ("1", 1), ("2", 0), ("2", 1)}
    for x in runs:
        assert x.config["trainer"] == "lockstep"
        kinds = [a.kind for a in repo.artifacts_of(st, x.id)]
        assert kinds.count("checkpoint") == 1 and "replay_buffer" in kinds and "model" in kinds
        assert {m[1] for m in repo.metrics_of(st, x.id)} >= {"train/episode_reward", "train/episode_length"}
        # each checkpoint's clock says how many runs its process trained together (a core's share)
        assert [v for _, _, v in repo.metrics_of(st, x.id, "clock/peers")] == [4.0], x.id  # its one checkpoint
    # the same command again trains nothing
    again = CliRunner().invoke(app, ["train", "expert", "--exp", "1,2", "--seeds", "0,1", "--lockstep",
                                     "--profile", "smoke", "--timesteps", "300"])
    assert again.exit_code == 0 and again.output.count("already trained") == 4
    # an evaluation of a lockstep run works unchanged
    ev = CliRunner().invoke(app, ["evaluate", "--run", str(runs[0].id)])
    assert ev.exit_code == 0, ev.output



def test_a_run_named_lockstep_trains_as_a_lockstep_group_of_one(matrix, tmp_path):
    """``train_expert(trainer="lockstep")`` (a queued lockstep job alone, ``--trainer lockstep``) makes
    exactly the run ``train_experts_lockstep`` of one makes: the same identity must mean the same
    weights. It used to train LeanSAC's single loop under the lockstep identity (weights 5.9e-4 apart)."""
    from capctl import pipeline
    from capctl.store import repo
    from capctl.store.db import Store

    made = []
    for how in ("train_expert", "group"):
        d = tmp_path / how
        st = Store(f"sqlite:///{d / 'capctl.db'}", results_dir=d)
        if how == "train_expert":
            out = pipeline.train_expert(st, matrix, exp="1", seed=3, profile="smoke", timesteps=300, trainer="lockstep")
        else:
            out = pipeline.train_experts_lockstep(st, matrix, pairs=[("1", 3)], profile="smoke", timesteps=300)[0]
        run = repo.get_run(st, out.run_id)
        model = SAC.load(d / repo.latest_artifact(st, run.id, "model").path, device="cpu")
        made.append((run.config_hash, [p.detach().clone() for p in model.policy.parameters()]))
        st.dispose()
    assert made[0][0] == made[1][0]
    assert all(torch.equal(a, b) for a, b in zip(made[0][1], made[1][1]))


@pytest.mark.parametrize(("args", "msg"), [
    (["--exp", "1,2", "--profile", "smoke"], "only with --lockstep"),
    (["--exp", "1", "--seeds", "0,x", "--lockstep", "--profile", "smoke"], "comma-separated integers"),
    (["--exp", "1,1", "--lockstep", "--profile", "smoke"], "repeated item"),
    (["--exp", "1,99", "--lockstep", "--profile", "smoke"], "99"),
    (["--exp", "1", "--lockstep", "--trainer", "lean", "--profile", "smoke"], "leave --trainer out"),
])
def test_cli_lockstep_bad_input_exit_2_nothing_written(tmp_path, monkeypatch, args, msg):
    db = tmp_path / "results" / "capctl.db"
    monkeypatch.setenv("CAPCTL_DB", f"sqlite:///{db}")
    monkeypatch.setenv("CAPCTL_RESULTS", str(db.parent))  # the artifacts too (default: next to the matrix)
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["train", "expert", *args])
    assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output
    assert not db.exists()


@pytest.mark.parametrize("fused", [False, True])
def test_stacked_adam_is_each_runs_own_adam_bit_for_bit(fused):
    """The stacked Adam (``lean_adam.StackedAdam``) on each run's slices is that run's own torch Adam, bit for
    bit: SB3's per-tensor Adam (``per_tensor``: ``lockstep-sb3adam``) or the fused kernel (LeanSAC's),
    with per-run learning rates, over several steps; the two Adams differ in the last bit."""
    from capctl.agents.lean_adam import StackedAdam

    g = torch.Generator().manual_seed(0)
    n, shapes, lrs = 3, [(64, 64), (64,), (1,)], [1e-3, 1e-3, 5e-4]  # vectorised bodies and scalar tails
    stacked = [torch.randn((n, *s), generator=g).requires_grad_(True) for s in shapes]
    own = [[torch.nn.Parameter(t[i].detach().clone()) for t in stacked] for i in range(n)]
    opts = [torch.optim.Adam(ps, lr=lr, fused=fused) for ps, lr in zip(own, lrs)]
    def zeros():
        return [(torch.zeros_like(t), torch.zeros_like(t)) for t in stacked]

    adam = StackedAdam(stacked, zeros(), [0.0] * n, (0.9, 0.999), 1e-8, per_tensor=not fused)
    other = StackedAdam([t.detach().clone() for t in stacked], zeros(), [0.0] * n, (0.9, 0.999), 1e-8,
                        per_tensor=fused)
    for k in range(6):
        runs = [0, 2] if k == 3 else list(range(n))  # run 1 sits one step out: its step count parts
        grads = [torch.randn(t.shape, generator=g) * 1e-2 for t in stacked]
        for t, other_t, gr in zip(stacked, other.params, grads):
            t.grad, other_t.grad = gr.clone(), gr.clone()
        for i in runs:
            for p, gr in zip(own[i], grads):
                p.grad = gr[i].clone()
            opts[i].step()
        with torch.no_grad():
            adam.step(lrs, runs)
            other.step(lrs, runs)
    for i in range(n):
        for t, p in zip(stacked, own[i]):
            assert torch.equal(t[i].detach(), p.detach()), (i, t.shape)
        assert opts[i].state[own[i][0]]["step"] == adam.steps[i] == (5 if i == 1 else 6)
    assert any(not torch.equal(a.detach(), b) for a, b in zip(stacked, other.params))  # the other Adam rounds otherwise
