"""End to end with the smoke profile: train, checkpoint, kill, resume, evaluate; rows in SQLite."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capctl.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _cli(tmp_path, *args):
    r = CliRunner().invoke(app, ["--results", str(tmp_path / "results"), *args])
    return r


def _db(tmp_path):
    con = sqlite3.connect(tmp_path / "results" / "capctl.db")
    con.row_factory = sqlite3.Row
    return con


def _wait_for(pred, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.2)
    return False


def _checkpoints(tmp_path):
    p = tmp_path / "results" / "capctl.db"
    if not p.exists():
        return 0
    try:
        con = sqlite3.connect(p, timeout=1)
        n = con.execute("select count(*) from artifacts where kind='checkpoint'").fetchone()[0]
        con.close()
        return n
    except sqlite3.OperationalError:
        return 0


def _train_until_checkpoints(tmp_path, args, n, sig):
    """Train a smoke expert in a subprocess and send it ``sig`` once ``n`` checkpoints are recorded."""
    env = {**os.environ, "CAPCTL_RESULTS": str(tmp_path / "results"), "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "capctl", "train", "expert", "--exp", "1", "--profile", "smoke", *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert _wait_for(lambda: _checkpoints(tmp_path) >= n), f"fewer than {n} checkpoint(s) were recorded"
        proc.send_signal(sig)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return env, cmd


# SIGTERM's resume runs slow only: the default suite resumes after one in
# test_corrupt_checkpoint_is_refused_and_the_previous_one_used
@pytest.mark.parametrize("sig", [signal.SIGKILL, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_train_kill_resume_evaluate(tmp_path, sig):
    _train_until_checkpoints(tmp_path, ["--timesteps", "1200", "--seed", "3"], 1, sig)
    con = _db(tmp_path)
    run = con.execute("select * from runs").fetchone()
    expected = "running" if sig == signal.SIGKILL else "interrupted"
    assert run["status"] == expected
    steps_before = [r[0] for r in con.execute(
        "select step from metrics where run_id=? and name='train/episode_reward' order by step", (run["id"],))]
    con.close()

    # the list command notices that a killed run is not running any more
    r = _cli(tmp_path, "runs")
    assert r.exit_code == 0, r.output
    if sig == signal.SIGKILL:
        assert "stale" in r.output

    # not finished: its model is not evaluated yet, one of its saved checkpoints is
    r = _cli(tmp_path, "evaluate", "--run", str(run["id"]), "--profile", "smoke", "--no-plot")
    assert r.exit_code == 2 and "not finished" in r.output and "checkpoints now" in r.output, r.output
    con = _db(tmp_path)
    first = con.execute("select min(step) from artifacts where run_id=? and kind='checkpoint'",
                        (run["id"],)).fetchone()[0]
    con.close()
    r = _cli(tmp_path, "evaluate", "--run", str(run["id"]), "--step", str(first), "--profile", "smoke", "--no-plot")
    assert r.exit_code == 0, r.output
    con = _db(tmp_path)
    (cfg,) = con.execute("select config from runs where kind='evaluation'").fetchone()
    assert json.loads(cfg)["policy_step"] == first
    con.close()

    con = _db(tmp_path)
    (last,) = con.execute("select max(step) from artifacts where run_id=? and kind='checkpoint'",
                          (run["id"],)).fetchone()
    con.close()
    r = _cli(tmp_path, "train", "expert", "--exp", "1", "--profile", "smoke", "--timesteps", "1200",
             "--seed", "3", "--resume")
    assert r.exit_code == 0, r.output
    assert f"run {run['id']} finished" in r.output
    shown = _cli(tmp_path, "runs", "show", str(run["id"]), "--no-config")  # the resume is on the record
    assert shown.exit_code == 0 and f"resumed from     step {last:,}" in shown.output, shown.output
    con = _db(tmp_path)
    rows = con.execute("select id, status, timesteps_done from runs where kind='expert'").fetchall()
    assert [tuple(x) for x in rows] == [(run["id"], "finished", 1200)]  # same run id, no second run
    steps = [r[0] for r in con.execute(
        "select step from metrics where run_id=? and name='train/episode_reward' order by id", (run["id"],))]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # unbroken: monotone, no duplicates
    assert steps[-1] <= 1200 and len(steps) >= 1
    ckpt = con.execute("select max(step) from artifacts where run_id=? and kind='checkpoint'",
                       (run["id"],)).fetchone()[0]
    assert ckpt == 1200
    assert set(steps_before) & set(steps) <= set(range(0, ckpt + 1))
    kinds = {r[0] for r in con.execute("select kind from artifacts where run_id=?", (run["id"],))}
    assert {"checkpoint", "replay_buffer", "model"} <= kinds
    con.close()

    # an identical finished config is not trained again
    r = _cli(tmp_path, "train", "expert", "--exp", "1", "--profile", "smoke", "--timesteps", "1200", "--seed", "3")
    assert r.exit_code == 0 and "already trained" in r.output

    r = _cli(tmp_path, "evaluate", "--run", str(run["id"]), "--profile", "smoke")
    assert r.exit_code == 0, r.output
    con = _db(tmp_path)
    ev = con.execute("select * from runs where kind='evaluation' order by id desc").fetchone()
    assert ev["parent_run_id"] == run["id"] and ev["status"] == "finished"
    res = con.execute("select * from eval_results where run_id=? order by state_index", (ev["id"],)).fetchall()
    assert [r["state_index"] for r in res] == list(range(6))
    assert all(0.0 <= r["duty_cycle"] <= 1.0 and r["min_deg"] <= r["rms_deg"] <= r["max_deg"] for r in res)
    trace = con.execute("select path from artifacts where run_id=? and kind='trace'", (ev["id"],)).fetchone()
    assert (tmp_path / "results" / trace[0]).exists()
    con.close()
    assert list((tmp_path / "results" / "figures").glob("*.png"))


def test_resume_without_interrupted_run_is_a_user_error(tmp_path):
    r = _cli(tmp_path, "train", "expert", "--exp", "1", "--profile", "smoke", "--resume")
    assert r.exit_code == 2
    assert "nothing to resume" in r.output


def test_pd_evaluation_recorded_and_reused(tmp_path):
    r = _cli(tmp_path, "evaluate", "--exp", "1", "--controller", "pd", "--horizon", "30")
    assert r.exit_code == 0, r.output
    r2 = _cli(tmp_path, "evaluate", "--exp", "1", "--controller", "pd", "--horizon", "30")
    assert r2.exit_code == 0 and "stored evaluation run" in r2.output
    con = _db(tmp_path)
    assert con.execute("select count(*) from runs where kind='evaluation'").fetchone()[0] == 1
    assert con.execute("select count(*) from eval_results").fetchone()[0] == 6
    r = _cli(tmp_path, "runs", "show", "1")
    assert r.exit_code == 0 and "duty" in r.output and "trace" in r.output


def test_same_seed_same_result(tmp_path):
    """Reproducible: two identical trainings (forced) give identical curves and models."""
    args = ["train", "expert", "--exp", "1", "--profile", "smoke", "--timesteps", "400", "--seed", "7", "--no-evaluate"]
    assert _cli(tmp_path, *args).exit_code == 0
    assert _cli(tmp_path, *args, "--force").exit_code == 0
    con = _db(tmp_path)
    curves = [[tuple(x) for x in con.execute(
        "select step, name, value from metrics where run_id=? order by id", (rid,))] for rid in (1, 2)]
    # the clock (when each checkpoint was saved, the seconds trained) is when, not what: the same
    # steps in both, every other point the same value
    clocks = [[(st, n) for st, n, _ in c if n.startswith("clock/")] for c in curves]
    assert clocks[0] == clocks[1] == [(300, "clock/unix_s"), (300, "clock/train_s"), (300, "clock/peers"),
                                      (400, "clock/unix_s"), (400, "clock/train_s"), (400, "clock/peers")], clocks
    assert {v for c in curves for _, n, v in c if n == "clock/peers"} == {1.0}  # each trained alone
    curves = [[x for x in c if not x[1].startswith("clock/")] for c in curves]
    assert curves[0] == curves[1] and curves[0]
    r = _cli(tmp_path, "runs", "show", "1", "--no-config")  # the clock, as times
    assert r.exit_code == 0 and re.search(r"trained for +0:00:\d\d \(its clock", r.output), r.output
    assert re.search(r"clock/unix_s +2 +20\d\d-\d\d-\d\d \d\d:\d\d:\d\d UTC", r.output), r.output
    cfg = con.execute("select config_hash, git_commit, versions from runs").fetchall()
    assert cfg[0][0] == cfg[1][0] and "torch" in cfg[0][2]
    from capctl.provenance import cpu  # and where it ran: the same code may differ in the last digits elsewhere

    assert json.loads(cfg[0][2])["cpu"] == cpu()


def test_corrupt_checkpoint_is_refused_and_the_previous_one_used(tmp_path):
    env, cmd = _train_until_checkpoints(tmp_path, ["--timesteps", "1500", "--seed", "4"], 2, signal.SIGTERM)
    con = _db(tmp_path)
    ck = con.execute("select step, path from artifacts where kind='checkpoint' order by step").fetchall()
    con.close()
    newest = tmp_path / "results" / ck[-1]["path"]
    with open(newest, "ab") as f:
        f.write(b"corrupted")
    r = subprocess.run(cmd + ["--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"skipping checkpoint at step {ck[-1]['step']}" in r.stderr and "changed since it was recorded" in r.stderr
    con = _db(tmp_path)
    run = con.execute("select status, timesteps_done from runs where kind='expert'").fetchone()
    assert tuple(run) == ("finished", 1500)
    steps = [x[0] for x in con.execute("select step from metrics where name='train/episode_reward' order by id")]
    assert steps == sorted(steps) and len(steps) == len(set(steps))
    con.close()


def test_checkpoint_curve_records_the_papers_metrics_per_checkpoint(tmp_path):
    """``capctl evaluate --run ID --checkpoints``: each checkpoint evaluated once, into the run's curve."""
    assert _cli(tmp_path, "train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate").exit_code == 0
    r = _cli(tmp_path, "evaluate", "--run", "1", "--checkpoints", "--horizon", "5")
    assert r.exit_code == 0, r.output
    con = _db(tmp_path)
    rows = con.execute("select step, name, value from metrics where run_id=1 and name like 'eval_5s/%' "
                       "order by step").fetchall()
    steps = sorted({x["step"] for x in rows})
    assert steps == [300, 600]  # the checkpoint every 300 steps and the final model at 600
    duty = {x["step"]: x["value"] for x in rows if x["name"] == "eval_5s/duty_cycle"}
    assert all(0.0 <= v <= 1.0 for v in duty.values())
    assert "600" in r.output and "duty_cycle" in r.output
    # the final checkpoint's numbers are the ones a plain evaluation over the same horizon gives
    ev = _cli(tmp_path, "evaluate", "--run", "1", "--horizon", "5", "--no-plot")
    assert ev.exit_code == 0
    rms = con.execute("select avg(rms_deg) from eval_results").fetchone()[0]
    (ck,) = [x["value"] for x in rows if x["name"] == "eval_5s/rms_deg" and x["step"] == 600]
    assert abs(rms - ck) < 1e-9
    again = _cli(tmp_path, "evaluate", "--run", "1", "--checkpoints", "--horizon", "5")
    assert again.exit_code == 0
    assert con.execute("select count(*) from metrics where name like 'eval_5s/%'").fetchone()[0] == len(rows)
    bad = _cli(tmp_path, "evaluate", "--checkpoints")
    assert bad.exit_code == 2 and "needs --run" in bad.output
    # one checkpoint over the same horizon (--step): the curve's number, stored, never the run's own
    one = _cli(tmp_path, "evaluate", "--run", "1", "--step", "300", "--horizon", "5", "--no-plot")
    assert one.exit_code == 0, one.output
    assert "at step 300" in one.output
    (sid,) = con.execute("select id from runs where kind='evaluation' and config like '%policy_step%'").fetchone()
    got = con.execute("select avg(rms_deg), avg(duty_cycle) from eval_results where run_id=?", (sid,)).fetchone()
    want = {x["name"]: x["value"] for x in rows if x["step"] == 300}
    assert abs(got[0] - want["eval_5s/rms_deg"]) < 1e-9 and abs(got[1] - want["eval_5s/duty_cycle"]) < 1e-9
    assert got[0] != rms  # the checkpoint is not the final model
    assert "stored evaluation run" in _cli(tmp_path, "evaluate", "--run", "1", "--step", "300", "--horizon", "5",
                                           "--no-plot").output
    from capctl.config import load_matrix
    from capctl.report.tables import Catalog
    from capctl.store.db import Store

    cat = Catalog(Store(f"sqlite:///{tmp_path / 'results' / 'capctl.db'}", create=False),
                  load_matrix(ROOT / "experiments.toml"))
    assert sid not in {e.id for e in cat.evaluations(1)}  # the reports never take it for run 1's evaluation
    for args, msg in ((["--run", "1", "--step", "123"], "it has: 300, 600"), (["--step", "300"], "needs --run"),
                      (["--run", "1", "--step", "300", "--checkpoints"], "not both")):
        b = _cli(tmp_path, "evaluate", *args, "--horizon", "5", "--no-plot")
        assert b.exit_code == 2 and msg in b.output and "Traceback" not in b.output, b.output
    # the picture of it
    fig = _cli(tmp_path, "plot", "runs", "--run", "1", "--metric", "eval_5s/duty_cycle", "--metric",
               "train/episode_reward", "--name", "ck")
    assert fig.exit_code == 0, fig.output
    png = tmp_path / "results" / "figures" / "ck.png"
    assert png.stat().st_size > 5000 and png.with_suffix(".pdf").exists()
    none = _cli(tmp_path, "plot", "runs", "--run", "1", "--metric", "eval_77s/duty_cycle")
    assert none.exit_code == 1 and "evaluate --run 1 --checkpoints --horizon 77" in none.output
    assert _cli(tmp_path, "plot", "runs", "--run", "1,x").exit_code == 2


def test_best_validation_selects_the_checkpoint_that_validates_best(tmp_path):
    """``model_selection = "best_validation"``: every checkpoint and the final model scored from the
    validation states, the best (duty, then RMS) handed on as the run's model, the final one kept."""
    import hashlib
    import json

    _, cli = _smoke_variant(tmp_path, 'model_selection = "best_validation"\nvalidation_horizon_s = 5.0\n')
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate")
    assert r.exit_code == 0, r.output
    assert "Its model: the" in r.output and "validation states" in r.output
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--seeds", "1,2", "--lockstep", "--no-evaluate")
    assert r.exit_code == 0, r.output
    con = _db(tmp_path)
    for run_id in (1, 2, 3):
        cfg = json.loads(con.execute("select config from runs where id=?", (run_id,)).fetchone()[0])
        assert cfg["selection"] == {"rule": "best_validation", "seed": 7000001, "horizon_s": 5.0}
        val = {}
        for x in con.execute("select step, name, value from metrics where run_id=? and name like 'val_5s/%'",
                             (run_id,)):
            val.setdefault(x["step"], {})[x["name"][len("val_5s/"):]] = x["value"]
        assert sorted(val) == [300, 600] and all(set(v) == {"duty_cycle", "rms_deg", "max_deg", "min_deg"}
                                                 for v in val.values())
        best = max(val, key=lambda k: (val[k]["duty_cycle"], -val[k]["rms_deg"], k))
        arts = {a["kind"]: a for a in con.execute("select * from artifacts where run_id=? and kind in "
                                                  "('model', 'final_model')", (run_id,))}
        assert arts["model"]["step"] == best and arts["final_model"]["step"] == 600
        source = arts["final_model"] if best == 600 else con.execute(
            "select * from artifacts where run_id=? and kind='checkpoint' and step=?", (run_id, best)).fetchone()
        assert arts["model"]["sha256"] == source["sha256"]
        data = (tmp_path / "results" / arts["model"]["path"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == arts["model"]["sha256"]
        assert json.loads(arts["model"]["meta"])["selected_step"] == best
    # validation scores differ between checkpoints: the rule was exercised, not a tie of identical runs
    assert len({round(x[0], 9) for x in con.execute("select value from metrics where name='val_5s/rms_deg'")}) > 1
    # the validation roll-outs change no training step: the final weights are a plain run's
    import torch
    from stable_baselines3 import SAC

    plain = _cli(tmp_path / "plain", "train", "expert", "--exp", "1", "--profile", "smoke")
    assert plain.exit_code == 0, plain.output
    pcon = _db(tmp_path / "plain")
    (ppath,) = pcon.execute("select path from artifacts where kind='model'").fetchone()
    (fpath,) = con.execute("select path from artifacts where run_id=1 and kind='final_model'").fetchone()
    a = SAC.load(tmp_path / "plain" / "results" / ppath, device="cpu").policy.state_dict()
    b = SAC.load(tmp_path / "results" / fpath, device="cpu").policy.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the selected model is what evaluate loads; the curve of checkpoints still ends at the final model
    ev = cli("evaluate", "--run", "1", "--checkpoints", "--horizon", "5")
    assert ev.exit_code == 0, ev.output
    steps = sorted({x[0] for x in con.execute("select step from metrics where run_id=1 and name like 'eval_5s/%'")})
    assert steps == [300, 600]


def _selecting_expert(where: Path, lines: str):
    """A smoke expert of experiment 1 (run 1) trained under ``best_validation`` over 5 s with ``lines``
    added to its profile: (the matrix, the results database, the selection it recorded)."""
    import json

    toml, cli = _smoke_variant(where, 'model_selection = "best_validation"\nvalidation_horizon_s = 5.0\n' + lines)
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate")
    assert r.exit_code == 0, r.output
    con = _db(where)
    return toml, con, json.loads(con.execute("select config from runs where id=1").fetchone()[0])["selection"]


def test_validation_states_sets_how_many_states_rank_the_weights(tmp_path):
    """``validation_states``: the weights are scored from that many validation states (recorded in the
    run's selection, so the run is another identity); unset, the experiment's ``eval_states`` and no
    ``states`` key (every stored run's identity kept: the test above)."""

    from stable_baselines3 import SAC

    from capctl.agents import experts
    from capctl.config import load_matrix
    from capctl.evaluation.batch import evaluate_policy

    toml, con, sel = _selecting_expert(tmp_path, "validation_states = 3\n")
    assert sel == {"rule": "best_validation", "seed": 7000001, "horizon_s": 5.0, "states": 3}
    rms = {x[0]: x[1] for x in con.execute("select step, value from metrics where run_id=1 and name='val_5s/rms_deg'")}
    (path,) = con.execute("select path from artifacts where run_id=1 and kind='checkpoint' and step=300").fetchone()
    pol = experts.policy_function(SAC.load(tmp_path / "results" / path, device="cpu"))
    base = load_matrix(toml).env_spec(1, profile="smoke").with_overrides(eval_seed=7000001, eval_horizon_s=5.0)
    three = evaluate_policy(base.with_overrides(eval_states=3), pol)
    six = evaluate_policy(base, pol)
    assert len(three.per_state) == 3 and len(six.per_state) == 6
    assert three.mean["rms_deg"] == pytest.approx(rms[300], rel=1e-9)
    assert six.mean["rms_deg"] != pytest.approx(rms[300], rel=1e-6)  # the three states are not the six's mean
    # drawn from the same seed, the three are the six's first three (twelve states would extend the six)
    assert [x["rms_deg"] for x in three.per_state] == pytest.approx([x["rms_deg"] for x in six.per_state[:3]],
                                                                    rel=1e-6)
    from capctl.cli.experiments import _profile_sets  # what `capctl experiments` says the profile sets

    assert "best_validation (3 states, 5 s)" in _profile_sets(load_matrix(toml).profile("smoke"))


def test_ranked_orders_by_the_selections_rank():
    """``ranked``: duty first (every stored run), then RMS, then the later step; ``"rms_deg"``: RMS first."""
    from capctl.pipeline import ranked

    scores = {100: {"duty_cycle": 0.9, "rms_deg": 20.0}, 200: {"duty_cycle": 0.5, "rms_deg": 3.0},
              300: {"duty_cycle": 0.9, "rms_deg": 15.0}, 400: {"duty_cycle": 0.5, "rms_deg": 3.0}}
    assert ranked(scores) == [300, 100, 400, 200]
    assert ranked(scores, "duty_cycle") == ranked(scores)
    assert ranked(scores, "rms_deg") == [400, 200, 300, 100]
    with pytest.raises(ValueError, match="unknown validation rank"):
        ranked(scores, "max_deg")


def test_validation_rank_ranks_the_weights_by_rms_and_is_recorded_only_when_set(tmp_path):
    """``validation_rank = "rms_deg"``: recorded in the run's selection (another identity), and the run
    hands on the weights with the lowest validation RMS; unset, no ``rank`` key (the test above)."""

    from capctl.config import load_matrix
    from capctl.pipeline import ranked

    toml, con, sel = _selecting_expert(tmp_path, 'validation_rank = "rms_deg"\n')
    assert sel == {"rule": "best_validation", "seed": 7000001, "horizon_s": 5.0, "rank": "rms_deg"}
    scores: dict[int, dict[str, float]] = {}
    for step, name, v in con.execute("select step, name, value from metrics where run_id=1 and name like 'val_5s/%'"):
        scores.setdefault(step, {})[name.split("/", 1)[1]] = v
    assert len(scores) >= 2
    (sel,) = con.execute("select value from metrics where run_id=1 and name='select/selected_step'").fetchone()
    assert int(sel) == ranked(scores, "rms_deg")[0]
    assert scores[int(sel)]["rms_deg"] == min(s["rms_deg"] for s in scores.values())
    from capctl.cli.experiments import _profile_sets

    assert "RMS first" in _profile_sets(load_matrix(toml).profile("smoke"))
    bad = tmp_path / "bad.toml"
    bad.write_text(toml.read_text().replace('validation_rank = "rms_deg"', 'validation_rank = "rms"'))
    r = CliRunner().invoke(app, ["--experiments", str(bad), "--results", str(tmp_path / "results"), "experiments"])
    assert r.exit_code == 2 and "profiles.smoke.validation_rank: expected 'duty_cycle' or 'rms_deg'" in r.output


def test_validation_every_keeps_the_best_weights_between_checkpoints(tmp_path):
    """``validation_every``: the policy scored between checkpoints too; the weights of a step kept
    while it is the best so far, so the run hands on the best of every validated step (single run
    and lockstep), and those weights score what was recorded for them."""
    import json

    from stable_baselines3 import SAC

    from capctl.agents import experts
    from capctl.config import load_matrix
    from capctl.evaluation.batch import evaluate_policy

    toml, cli = _smoke_variant(tmp_path, 'model_selection = "best_validation"\nvalidation_horizon_s = 5.0\n'
                                         "validation_every = 100\n")
    assert cli("train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate").exit_code == 0
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--seeds", "1,2", "--lockstep", "--no-evaluate")
    assert r.exit_code == 0, r.output
    vspec = load_matrix(toml).env_spec(1, profile="smoke").with_overrides(eval_seed=7000001, eval_horizon_s=5.0)
    con = _db(tmp_path)
    between = 0
    for run_id in (1, 2, 3):
        cfg = json.loads(con.execute("select config from runs where id=?", (run_id,)).fetchone()[0])
        assert cfg["selection"]["every"] == 100
        val = {}
        for x in con.execute("select step, name, value from metrics where run_id=? and name like 'val_5s/%'",
                             (run_id,)):
            val.setdefault(x["step"], {})[x["name"][len("val_5s/"):]] = x["value"]
        assert sorted(val) == [100, 200, 300, 400, 500, 600]
        # every step scored its own weights (a lockstep run exports them before each validation)
        assert len({round(v["rms_deg"], 9) for v in val.values()}) == 6
        best = max(val, key=lambda k: (val[k]["duty_cycle"], -val[k]["rms_deg"], k))
        model = con.execute("select * from artifacts where run_id=? and kind='model'", (run_id,)).fetchone()
        kept = con.execute("select * from artifacts where run_id=? and kind='validation_best'", (run_id,)).fetchall()
        assert model["step"] == best and len(kept) <= 1
        if best % 300:
            between += 1
            assert kept and kept[0]["step"] == best and kept[0]["sha256"] == model["sha256"]
        # the handed-on weights score, from the validation states, what was recorded for their step
        pol = experts.policy_function(SAC.load(tmp_path / "results" / model["path"], device="cpu"))
        res = evaluate_policy(vspec, pol).mean
        if best != 600:  # the final model is one update past the checkpoint scored at its step
            assert res["rms_deg"] == pytest.approx(val[best]["rms_deg"], rel=1e-9)
            assert res["duty_cycle"] == pytest.approx(val[best]["duty_cycle"], abs=1e-12)
    assert between >= 1, "no run picked weights between checkpoints: the test did not exercise validation_every"
    # the checkpoint curve evaluates the kept weights too: a point at their step beside the checkpoints
    for run_id in (1, 2, 3):
        ev = cli("evaluate", "--run", str(run_id), "--checkpoints", "--horizon", "5")
        assert ev.exit_code == 0, ev.output
        kept = {x[0] for x in con.execute("select step from artifacts where run_id=? and kind='validation_best'",
                                          (run_id,))}
        steps = {x[0] for x in con.execute("select step from metrics where run_id=? and name like 'eval_5s/%'",
                                           (run_id,))}
        assert steps == {300, 600} | kept
    _, bad_cli = _smoke_variant(tmp_path / "bad", "validation_every = 100\n")  # smoke hands on its final model
    bad = bad_cli("experiments")
    assert bad.exit_code == 2 and "validation_every" in bad.output and "best_validation" in bad.output
    assert not (tmp_path / "bad" / "results").exists()


def test_resume_scores_a_checkpoint_whose_score_was_lost(tmp_path):
    """A process killed between saving a checkpoint and recording its validation score: the resume
    from that checkpoint scores it first, so the selection can still hand it on."""
    from stable_baselines3 import SAC

    from capctl.agents import experts
    from capctl.config import load_matrix
    from capctl.evaluation.batch import evaluate_policy

    toml, cli = _smoke_variant(tmp_path, 'model_selection = "best_validation"\nvalidation_horizon_s = 5.0\n')
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "capctl", "--experiments", str(toml), "--results", str(tmp_path / "results"),
           "train", "expert", "--exp", "1", "--profile", "smoke"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait_for(lambda: _checkpoints(tmp_path) >= 1), "no checkpoint was recorded"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    con = _db(tmp_path)
    con.execute("delete from metrics where name like 'val_5s/%' and step = 300")  # the score that was lost
    con.commit()
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--resume")
    assert r.exit_code == 0, r.output
    val = {x["step"]: x["value"] for x in con.execute("select step, value from metrics where run_id = 1 and "
                                                      "name = 'val_5s/rms_deg'")}
    assert sorted(val) == [300, 600]
    ck = con.execute("select path from artifacts where run_id = 1 and kind = 'checkpoint' and step = 300").fetchone()
    pol = experts.policy_function(SAC.load(tmp_path / "results" / ck["path"], device="cpu"))
    vspec = load_matrix(toml).env_spec(1, profile="smoke").with_overrides(eval_seed=7000001, eval_horizon_s=5.0)
    assert evaluate_policy(vspec, pol).mean["rms_deg"] == pytest.approx(val[300], rel=1e-9)  # its own weights
    con.close()


def _smoke_variant(where: Path, lines: str):
    """A copy of the matrix (and its model) under ``where`` with ``lines`` opening the smoke profile,
    and a CLI runner on that copy with its results under ``where``."""
    import shutil

    text = (ROOT / "experiments.toml").read_text()
    assert "[profiles.smoke]\n" in text
    where.mkdir(parents=True, exist_ok=True)
    toml = where / "experiments.toml"
    toml.write_text(text.replace("[profiles.smoke]\n", "[profiles.smoke]\n" + lines, 1))
    shutil.copytree(ROOT / "models", where / "models")

    def cli(*args):
        return CliRunner().invoke(app, ["--experiments", str(toml), "--results", str(where / "results"), *args])

    return toml, cli


def test_resume_drops_the_best_weights_kept_after_its_checkpoint(tmp_path):
    """A resume from step S removes the ``validation_best`` weights recorded after S (rows and
    files): their scores are deleted with the rest of the curve after S, so they could not be ranked."""
    from capctl import pipeline
    from capctl.store import repo
    from capctl.store.db import Store

    st = Store(f"sqlite:///{tmp_path / 'r.db'}", results_dir=tmp_path)
    exp = repo.ensure_experiment(st, "1", 1, "default", "test", ())
    run = repo.create_run(st, name="r", kind="expert", experiment_id=exp, config={"x": 1}, versions={},
                          git_commit=None)
    for step in (100, 400):
        f = tmp_path / f"model_val_{step}.zip"
        f.write_bytes(b"weights %d" % step)
        repo.add_artifact(st, run, "validation_best", f, step=step)
    ck = tmp_path / "checkpoint_400.zip"
    ck.write_bytes(b"checkpoint")
    repo.add_artifact(st, run, "checkpoint", ck, step=400)
    pipeline._drop_artifacts_after(st, run, "validation_best", 300)
    assert [a.step for a in repo.artifacts_of(st, run, "validation_best")] == [100]
    assert (tmp_path / "model_val_100.zip").exists() and not (tmp_path / "model_val_400.zip").exists()
    assert [a.step for a in repo.artifacts_of(st, run, "checkpoint")] == [400]  # other kinds untouched
    st.dispose()


def test_the_cli_reads_the_git_commit_as_it_starts():
    """A long-lived worker records the commit of the code it imported at its start, not the checkout's
    HEAD when it records a run later (after more commits): the CLI reads it once, first thing."""
    from capctl.provenance import git_commit

    git_commit.cache_clear()
    r = CliRunner().invoke(app, ["experiments"])
    assert r.exit_code == 0, r.output
    assert git_commit.cache_info().currsize == 1  # read by the command's start, though it records no run
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert head and git_commit().removesuffix("+dirty") == head
