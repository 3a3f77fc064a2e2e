"""The queue: dependent jobs, atomic claims by parallel workers, crash recovery, retries."""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capctl import pipeline, queue
from capctl.cli import app
from capctl.config import load_matrix
from capctl.errors import UserError
from capctl.store import repo
from capctl.store.db import Store

ROOT = Path(__file__).resolve().parents[1]


def _worker(results, name, stale_after=120.0):
    """A worker process (``name`` is only the test's; workers name themselves host:pid)."""
    env = {**os.environ, "CAPCTL_RESULTS": str(results), "PYTHONUNBUFFERED": "1"}
    env.pop("CAPCTL_HOST", None)
    return subprocess.Popen([sys.executable, "-m", "capctl", "worker", "--stale-after", str(stale_after),
                             "--heartbeat", str(min(10.0, stale_after / 3))], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def test_expansion_has_dependencies_and_is_idempotent(store):
    m = load_matrix()
    out = queue.expand(store, m, experiments=["1", "2"], profile="smoke", ablations=["algo", "learner"])
    again = queue.expand(store, m, experiments=["1", "2"], profile="smoke", ablations=["algo", "learner"])
    assert again.created == 0 and sorted(set(again.jobs)) == sorted(set(out.jobs))
    jobs = {j.label: j for j in queue.jobs(store)}
    # exp 1: pd eval, expert, its eval, rollout, gail-sac, gail-ppo and their evals; exp 2 also has ddpg
    # DDPG's default trainer since session 20 (LeanDDPG), named in the job
    assert "expert ddpg exp 2 seed 0 (lean)" in jobs and not any(k.startswith("expert ddpg exp 1") for k in jobs)
    assert "gail-ppo exp 1 seed 0 (2048 steps)" in jobs  # one PPO round: the smoke budget is shorter
    con = sqlite3.connect(store.results_dir / "capctl.db")
    deps = {(a, b) for a, b in con.execute("select job_id, depends_on from job_deps")}
    assert (jobs["rollout exp 1 seed 0"].id, jobs["expert sac exp 1 seed 0"].id) in deps
    learner = jobs["gail-sac exp 1 seed 0 (lean-sb3adam)"]  # the learners' default trainer, named in the job
    assert learner.spec["trainer"] == "lean-sb3adam" and queue.job_learner_trainer(learner.spec) == "lean-sb3adam"
    assert (learner.id, jobs["rollout exp 1 seed 0"].id) in deps
    # only the pd evaluations and the experts are ready at first
    ready = {j.label.split(" exp")[0] for j in queue.jobs(store)
             if not any(a == j.id for a, _ in deps)}
    assert ready == {"evaluate pd", "expert sac", "expert ddpg"}


def test_variants_only_queues_an_ablations_variant_runs_and_what_they_read(store):
    """``--variants-only``: the ablations' variants (here the smaller-buffer learner, with another
    learner trainer; the DDPG expert), not the matrix's own runs beside them (the all-transitions
    learner, the SAC expert's evaluation, PD); the SAC expert and rollouts a learner variant reads are
    the same jobs as the full expansion's. Without --ablations, a clear error and nothing queued."""
    m = load_matrix()
    full = queue.expand(store, m, experiments=["1"], profile="smoke")
    before = {j.id for j in queue.jobs(store)}
    out = queue.expand(store, m, experiments=["1", "2"], stages=["imitate", "evaluate"], profile="smoke",
                       ablations=["expert-buffer", "algo"], variants_only=True, learner_trainer="lockstep-sb3adam")
    new = {j.label for j in queue.jobs(store) if j.id not in before}
    buf = m.imitation_for("smoke").ablation_expert_buffer
    assert new == {f"gail-sac buffer {buf} exp 1 seed 0 (lockstep-sb3adam)",
                   f"evaluate gail-sac buffer {buf} exp 1 seed 0 (lockstep-sb3adam)",
                   "expert ddpg exp 2 seed 0 (lean)", "evaluate expert ddpg exp 2 seed 0 (lean)"}, new
    jobs = {j.label: j.id for j in queue.jobs(store)}
    assert jobs["expert sac exp 1 seed 0"] in full.jobs and jobs["rollout exp 1 seed 0"] in out.jobs
    assert out.created == 4
    with pytest.raises(UserError, match="variants only: the ablations' variant runs, and no ablation is named"):
        queue.expand(store, m, experiments=["3"], profile="smoke", variants_only=True)
    assert not any(j.label.endswith("exp 3 seed 0") for j in queue.jobs(store))
    r = CliRunner().invoke(app, ["--results", str(store.results_dir), "queue", "--exp", "3", "--variants-only"])
    assert r.exit_code == 2 and "name them with --ablations" in r.output, r.output


def test_finished_expert_is_not_queued_again(store, results):
    r = CliRunner().invoke(app, ["--results", str(results), "train", "expert", "--exp", "1", "--profile", "smoke"])
    assert r.exit_code == 0, r.output
    queue.expand(store, load_matrix(), experiments=["1"], stages=["expert"], profile="smoke")
    (job,) = queue.jobs(store)
    assert job.status == "done" and job.run_id == 1


def test_stored_evaluations_are_queued_as_done_and_missing_ones_as_work(store, results):
    """An evaluation job whose evaluation is stored (PD's, a finished expert's) is added as done with
    that run, as a finished expert's job is: ``capctl status`` counts only the work left. An
    evaluation not stored yet (here at another T) is queued as work."""
    for args in (("train", "expert", "--exp", "1", "--profile", "smoke"),
                 ("evaluate", "--run", "1", "--profile", "smoke"),
                 ("evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke")):
        r = CliRunner().invoke(app, ["--results", str(results), *args])
        assert r.exit_code == 0, r.output
    evals = {r.parent_run_id: r.id for r in repo.list_runs(store, kind="evaluation")}
    out = queue.expand(store, load_matrix(), experiments=["1"], stages=["expert", "evaluate"], profile="smoke")
    jobs = {j.label: j for j in queue.jobs(store)}
    assert out.created == 3 and set(jobs) == {"evaluate pd exp 1", "expert sac exp 1 seed 0",
                                              "evaluate expert sac exp 1 seed 0"}
    assert {k: (j.status, j.run_id) for k, j in jobs.items()} == {
        "evaluate pd exp 1": ("done", evals[None]), "expert sac exp 1 seed 0": ("done", 1),
        "evaluate expert sac exp 1 seed 0": ("done", evals[1])}
    r = CliRunner().invoke(app, ["--results", str(results), "status"])
    assert r.exit_code == 0 and re.search(r"evaluate\s*│\s*0\s*│\s*0\s*│\s*2\s*│", r.output), r.output
    # quick's T is another horizon: its PD evaluation is not stored, so that job is work to do
    queue.expand(store, load_matrix(), experiments=["1"], stages=["evaluate"], profile="quick")
    pd_quick = [j for j in queue.jobs(store) if j.label == "evaluate pd exp 1" and j.spec["profile"] == "quick"]
    assert [(j.status, j.run_id) for j in pd_quick] == [("queued", None)]


def test_two_workers_run_every_job_exactly_once(store, results):
    m = load_matrix()
    n = 16
    for i in range(n):  # many tiny jobs: short PD evaluations, each its own config
        queue.add_job(store, "evaluate", "1", f"pd {i}", {"exp": "1", "profile": "smoke", "controller": "pd",
                                                          "horizon_s": 0.5 + 0.1 * i})
    procs = [_worker(results, f"w{k}") for k in range(2)]
    outs = [p.communicate(timeout=300)[0].decode() for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    jobs = queue.jobs(store)
    assert [j.status for j in jobs] == ["done"] * n
    # a job tried twice: the workers' lines that say why (a failure, a dead worker, a hand-back) first
    why = [ln for o in outs for ln in o.splitlines() if any(w in ln for w in ("fail", "dead", "hand", "Error"))]
    assert all(j.attempts == 1 for j in jobs), ([(j.id, j.attempts) for j in jobs if j.attempts != 1], why, outs)
    assert len({j.run_id for j in jobs}) == n  # one evaluation run per job, none twice
    assert len(repo.list_runs(store, kind="evaluation")) == n
    workers = {j.worker for j in jobs}
    assert workers <= {repo.process_name(p.pid) for p in procs}  # host:pid, unique
    del m


def test_killed_worker_job_is_recovered_and_resumed(store, results):
    m = load_matrix()
    queue.add_job(store, "expert", "1", "expert", {"exp": "1", "algo": "sac", "reward": None, "seed": 5,
                                                   "profile": "smoke"})
    p = _worker(results, "doomed", stale_after=1.0)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        if any(a.kind == "checkpoint" for r in repo.list_runs(store, kind="expert")
               for a in repo.artifacts_of(store, r.id)):
            break
        time.sleep(0.2)
    else:
        pytest.fail("no checkpoint")
    p.send_signal(signal.SIGKILL)
    p.wait()
    (job,) = queue.jobs(store)
    assert job.status == "running"  # dead, but nobody knows yet
    time.sleep(1.5)
    p2 = _worker(results, "rescuer", stale_after=1.0)
    out = p2.communicate(timeout=300)[0].decode()
    assert p2.returncode == 0, out
    (job,) = queue.jobs(store)
    # the killed attempt had checkpointed, so it is not counted: one attempt, the rescuer's
    assert job.status == "done" and job.attempts == 1 and job.worker == repo.process_name(p2.pid)
    (run,) = repo.list_runs(store, kind="expert")
    assert run.id == job.run_id and run.status == "finished" and run.timesteps_done == 600
    steps = [s for s, _, _ in repo.metrics_of(store, run.id, "train/episode_reward")]
    assert steps == sorted(steps) and len(steps) == len(set(steps))
    del m


def test_failing_job_retried_recorded_and_dependents_wait(store, results):
    bad, _ = queue.add_job(store, "expert", "1", "bad expert", {"exp": "1", "algo": "ppo", "reward": None,
                                                                "seed": 0, "profile": "smoke"}, max_attempts=2)
    dep, _ = queue.add_job(store, "evaluate", "1", "eval of bad", {"exp": "1", "profile": "smoke",
                                                                   "of": "dependency"}, deps=[bad])
    ok, _ = queue.add_job(store, "evaluate", "1", "pd", {"exp": "1", "profile": "smoke", "controller": "pd",
                                                         "horizon_s": 1.0})
    n = queue.work(store, load_matrix(), worker="t", poll_s=0.05)
    assert n == 1
    jobs = {j.id: j for j in queue.jobs(store)}
    assert jobs[ok].status == "done"
    assert jobs[bad].status == "failed" and jobs[bad].attempts == 2 and "ppo is a learner ablation" in jobs[bad].error
    assert jobs[dep].status == "queued"
    why = queue.blocked(store)
    assert dep in why and f"job {bad}" in why[dep] and "failed" in why[dep]
    r = CliRunner().invoke(app, ["--results", str(results), "status"])
    assert r.exit_code == 0 and "failed" in r.output and "waiting" in r.output


def test_status_counts_the_training_left_from_each_jobs_budget(store, results):
    """``capctl status`` sums the steps the queue's expert and learner jobs have left: a queued job's
    whole budget (its own timesteps, else the matrix's for its experiment and profile), none for a
    job that waits for a failed one (blocked: it will not run) or a done one."""
    from sqlalchemy import update

    from capctl.store.models import Job

    m = load_matrix()
    queue.expand(store, m, experiments=["1"], profile="smoke")  # expert, rollout, learner, evaluations
    queue.expand(store, m, experiments=["2"], stages=["expert"], profile="smoke", timesteps=5000)
    bad, _ = queue.add_job(store, "expert", "3", "bad expert", {"exp": "3", "algo": "ppo", "reward": None,
                                                                "seed": 0, "profile": "smoke"}, max_attempts=1)
    queue.add_job(store, "evaluate", "3", "eval of bad", {"exp": "3", "profile": "smoke", "of": "dependency"},
                  deps=[bad])
    learner = next(j for j in queue.jobs(store) if j.stage == "imitate")
    lsteps = learner.spec.get("timesteps") or m.budget("1", "smoke")

    def left() -> str:
        r = CliRunner().invoke(app, ["--results", str(results), "status"])
        assert r.exit_code == 0, r.output
        out = " ".join(r.output.split())
        return out[out.index("training left:"):] if "training left:" in out else ""

    want = m.budget("1", "smoke") + 5000 + m.budget("3", "smoke")
    assert left().startswith(f"training left: {want:,} expert steps (3 job(s)), {lsteps:,} learner steps "
                             f"(1 job(s)) (a queued job counts its whole budget"), left()
    assert "at the rate" not in left()  # nothing runs: no rate to tell how long
    with store.session() as s:  # the bad expert fails: it and the evaluation that waits for it are no work left
        s.execute(update(Job).where(Job.id == bad).values(status="failed"))
    assert left().startswith(f"training left: {want - m.budget('3', 'smoke'):,} expert steps (2 job(s)), "
                             f"{lsteps:,} learner steps (1 job(s))"), left()
    with store.session() as s:  # experiment 1's expert fails: its learner waits, blocked, and is no work left
        s.execute(update(Job).where(Job.stage == "expert", Job.experiment == "1").values(status="failed"))
    assert left().startswith("training left: 5,000 expert steps (1 job(s)) (a queued"), left()
    with store.session() as s:
        s.execute(update(Job).where(Job.stage.in_(["expert", "imitate"])).values(status="done"))
    assert left() == ""


def test_run_exp_smoke_prints_table_2(results):
    r = CliRunner().invoke(app, ["--results", str(results), "run", "--exp", "1", "--profile", "smoke",
                                 "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "Table 2" in r.output and "learner" in r.output and "expert" in r.output
    con = sqlite3.connect(results / "capctl.db")
    kinds = dict(con.execute("select kind, count(*) from runs where status='finished' group by kind"))
    assert kinds == {"expert": 1, "rollout": 1, "learner": 1, "evaluation": 3}


def test_worker_trains_ready_experts_in_lockstep(store, results):
    """Four ready SAC expert jobs queued with the lockstep trainer, one worker with --lockstep 3: a
    lockstep group of three, then the fourth alone as a lockstep group of one (its trainer is the job's)."""
    m = load_matrix()
    queue.expand(store, m, experiments=["1", "2"], stages=["expert"], profile="smoke", seeds=[0, 1],
                 trainer="lockstep", timesteps=200)
    assert sum(j.stage == "expert" for j in queue.jobs(store)) == 4
    events = []
    n = queue.work(store, m, worker="w", lockstep=3, on_event=lambda ev, job, msg: events.append((ev, job.id, msg)))
    jobs = queue.jobs(store)
    assert n == len(jobs) and {j.status for j in jobs} == {"done"}
    assert sum(1 for ev, _, msg in events if ev == "start" and msg == "lockstep x3") == 3
    runs = repo.list_runs(store, kind="expert")
    assert len(runs) == 4 and {r.status for r in runs} == {"finished"}
    assert [r.config.get("trainer") for r in runs] == ["lockstep"] * 4
    assert {j.run_id for j in queue.jobs(store) if j.stage == "expert"} == {r.id for r in runs}


def test_short_jobs_go_first_so_that_ready_learners_train_as_one_lockstep_group(store):
    """Claims as a worker with --lockstep 2 makes them (nothing runs: each claimed job is marked done).
    Rollouts and evaluations are taken before the long stages, so both experiments' rollouts are
    done before a learner is claimed, and the two learners go as one group. Oldest-first took
    experiment 1's learner as soon as its rollout was done, alone (experiment 2's rollout was younger)."""
    m = load_matrix()
    queue.expand(store, m, experiments=["1", "2"], profile="smoke", trainer="lockstep", baseline=False)
    taken = []
    while (job := queue.claim(store, "w")) is not None:
        group = queue.claim_lockstep(store, "w", job, 2)
        taken.append([j.label for j in group])
        for j in group:
            queue.finish(store, j.id, None, "w")
    learners = [g for g in taken if any(label.startswith("gail-sac") for label in g)]
    assert learners == [["gail-sac exp 1 seed 0 (lockstep)", "gail-sac exp 2 seed 0 (lockstep)"]], taken
    first_learner = taken.index(learners[0])
    assert [g[0].split()[0] for g in taken[:first_learner]] == ["expert", "rollout", "rollout", "evaluate", "evaluate"]
    assert [g[0].split()[0] for g in taken[first_learner + 1:]] == ["evaluate", "evaluate"]
    assert {j.status for j in queue.jobs(store)} == {"done"}


def test_learner_lockstep_sets_the_group_size_of_learners_alone(store, results):
    """``capctl run --lockstep 3 --learner-lockstep 1``: experts three to a process, learners one
    (a group of learners may outlast a working session where one alone does not, docs/lockstep.md).
    Claims as such a worker makes them (nothing runs); a bad N is refused with nothing started."""
    m = load_matrix()
    queue.expand(store, m, experiments=["1", "2", "3"], profile="smoke", trainer="lockstep", baseline=False)
    taken = []
    while (job := queue.claim(store, "w")) is not None:
        group = queue.claim_lockstep(store, "w", job, queue.lockstep_limit(job, 3, 1))
        taken.append([j.stage for j in group])
        for j in group:
            queue.finish(store, j.id, None, "w")
    assert ["expert"] * 3 in taken and ["imitate"] in taken
    assert sorted(len(g) for g in taken if g[0] == "imitate") == [1, 1, 1]
    assert queue.lockstep_limit(job=next(j for j in queue.jobs(store) if j.stage == "imitate"), lockstep=3) == 3
    for args in (["--learner-lockstep", "0"], ["--backend", "ray", "--learner-lockstep", "1"]):
        r = CliRunner().invoke(app, ["--results", str(results), "run", *args])
        assert r.exit_code == 2 and "--learner-lockstep" in r.output, r.output


def test_a_jobs_run_never_depends_on_the_worker_that_claims_it(tmp_path):
    """The same queue drained by a worker with --lockstep 1 and by one with --lockstep 3 makes runs of
    the same identities; jobs queued with the default trainer are never grouped."""
    m = load_matrix()
    made = {}
    for trainer in (None, "lockstep"):
        for n in (1, 3):
            d = tmp_path / f"{trainer}-{n}"
            st = Store(f"sqlite:///{d / 'capctl.db'}", results_dir=d)
            queue.expand(st, m, experiments=["1", "2"], stages=["expert"], profile="smoke", trainer=trainer,
                         baseline=False, timesteps=200)  # past learning_starts (100): updates that could differ
            events: list[str] = []
            queue.work(st, m, worker="w", lockstep=n, on_event=lambda ev, job, msg, seen=events: seen.append(msg))
            made[trainer, n] = sorted(r.config_hash for r in repo.list_runs(st, kind="expert"))
            if trainer is None:
                assert "lockstep x2" not in events  # a lean job trains alone under any worker
            st.dispose()
        assert made[trainer, 1] == made[trainer, 3]
    assert made[None, 1] != made["lockstep", 1]  # the trainer is part of the run's identity
    expected = sorted(repo.config_hash(pipeline.expert_config(m, k, "sac", None, 0, "smoke", 200, "lockstep"))
                      for k in ("1", "2"))
    assert made["lockstep", 3] == expected


def test_queue_trainer_is_checked_and_named_in_the_job(store, results):
    m = load_matrix()
    with pytest.raises(UserError, match="unknown trainer 'fast'"):
        queue.expand(store, m, experiments=["1"], stages=["expert"], profile="smoke", trainer="fast")
    assert queue.jobs(store) == []
    # DDPG trains alone: an ablation queued with --trainer lockstep trains it lean (its default), and
    # the job names it (a DDPG job that names no trainer means SB3's own, as it did when it was queued)
    queue.expand(store, m, experiments=["2"], stages=["expert"], ablations=["algo"], profile="smoke",
                 trainer="lockstep", baseline=False)
    specs = {j.spec["algo"]: j for j in queue.jobs(store)}
    assert specs["sac"].spec["trainer"] == "lockstep" and "(lockstep)" in specs["sac"].label
    assert specs["ddpg"].spec["trainer"] == "lean" and specs["ddpg"].label == "expert ddpg exp 2 seed 0 (lean)"
    assert queue.job_expert_trainer(m, specs["ddpg"].spec) == "lean"
    old_job = {k: v for k, v in specs["ddpg"].spec.items() if k != "trainer"}
    assert queue.job_expert_trainer(m, old_job) == queue.JOB_DDPG_TRAINER == "sb3"
    assert queue.job_expert_trainer(m, {k: v for k, v in specs["sac"].spec.items() if k != "trainer"}) is None
    # --trainer lean is the default: the same jobs as none
    assert queue.expand(store, m, experiments=["2"], stages=["expert"], ablations=["algo"], profile="smoke",
                        trainer="lean", baseline=False).created == 1  # the lean SAC expert; DDPG's is there
    # --trainer sb3: SB3's own DDPG, as a job that names no trainer (the key such jobs always had)
    assert queue.expand(store, m, experiments=["2"], stages=["expert"], ablations=["algo"], profile="smoke",
                        trainer="sb3", baseline=False).created == 2
    sb3_ddpg = [j for j in queue.jobs(store) if j.spec["algo"] == "ddpg" and "trainer" not in j.spec]
    assert len(sb3_ddpg) == 1 and sb3_ddpg[0].label == "expert ddpg exp 2 seed 0"
    assert queue.expand(store, m, experiments=["2"], stages=["expert"], ablations=["algo"], profile="smoke",
                        baseline=False).created == 0
    r = CliRunner().invoke(app, ["--results", str(results), "queue", "--exp", "1", "--trainer", "fast",
                                 "--profile", "smoke"])
    assert r.exit_code == 2 and "unknown trainer 'fast'" in r.output
    r = CliRunner().invoke(app, ["--results", str(results), "run", "--trainer", "lockstep"])
    assert r.exit_code == 2 and "--trainer goes with --exp" in r.output




def test_learner_trainer_is_the_learners_alone(store, results):
    """``--learner-trainer`` sets the GAIL-SAC learners' trainer apart from the experts', and may be
    ``lean-sb3adam`` (which experts do not have: naming it as --trainer says where it goes)."""
    from capctl import pipeline

    assert set(queue.LEARNER_TRAINERS) == set(pipeline.LEARNER_TRAINERS["sac"])  # the queue offers what imitate has
    m = load_matrix()
    for bad, msg in (({"trainer": "lean-sb3adam"}, "--learner-trainer lean-sb3adam"),
                     ({"learner_trainer": "fast"}, "unknown learner trainer 'fast'")):
        with pytest.raises(UserError, match=msg):
            queue.expand(store, m, experiments=["1"], profile="smoke", **bad)
    assert queue.jobs(store) == []
    queue.expand(store, m, experiments=["1"], stages=["expert", "rollout", "imitate"], profile="smoke",
                 seeds=[3], learner_trainer="lean-sb3adam", ablations=["learner"])
    by_stage = {(j.stage, j.spec.get("learner")): j for j in queue.jobs(store)}
    sac, ppo = by_stage["imitate", "sac"], by_stage["imitate", "ppo"]
    assert sac.spec == {"exp": "1", "method": "gail", "learner": "sac", "expert_buffer": None, "seed": 3,
                        "profile": "smoke", "trainer": "lean-sb3adam"} and "(lean-sb3adam)" in sac.label
    assert "trainer" not in by_stage["expert", None].spec  # the expert keeps its default (lean)
    assert "trainer" not in ppo.spec  # GAIL-PPO has one trainer
    # with --trainer lockstep, --learner-trainer lean gives lockstep experts and lean (fused Adam) learners:
    # a learner job that names no trainer, as every default learner job queued before issue 19 made
    # lean-sb3adam the default, so those jobs keep their keys and still train what they meant
    queue.expand(store, m, experiments=["2"], stages=["expert", "rollout", "imitate"], profile="smoke",
                 trainer="lockstep", learner_trainer="lean")
    two = {j.stage: j for j in queue.jobs(store) if j.experiment == "2"}
    assert two["expert"].spec["trainer"] == "lockstep" and "trainer" not in two["imitate"].spec
    assert queue.job_learner_trainer(two["imitate"].spec) == queue.JOB_LEARNER_TRAINER == "lean"
    assert queue.job_learner_trainer({"method": "gail", "learner": "ppo"}) is None  # SB3's PPO, its only one
    n = len(queue.jobs(store))
    r = CliRunner().invoke(app, ["--results", str(results), "queue", "--exp", "1", "--learner-trainer", "fast",
                                 "--profile", "smoke"])
    assert r.exit_code == 2 and "unknown learner trainer 'fast'" in r.output
    r = CliRunner().invoke(app, ["--results", str(results), "queue", "--exp", "1", "--trainer", "lean-sb3adam"])
    assert r.exit_code == 2 and "--learner-trainer lean-sb3adam" in r.output
    r = CliRunner().invoke(app, ["--results", str(results), "run", "--learner-trainer", "lean"])
    assert r.exit_code == 2 and "--learner-trainer goes with --exp" in r.output
    assert len(queue.jobs(store)) == n  # nothing queued by the refused commands


def test_dequeue_takes_queued_jobs_and_their_dependents_off_and_queue_adds_them_back(store, results):
    """``capctl dequeue``: the queued jobs that match every option, with the queued jobs that depend on
    them (a learner's evaluation); nothing else. Bad input and non-queued jobs are refused with
    nothing removed; queuing the same jobs again adds them back, with their old keys."""
    m = load_matrix()
    queue.expand(store, m, experiments=["1", "2"], profile="smoke", trainer="lockstep")
    before = {j.id: j for j in queue.jobs(store)}
    expert = next(j for j in before.values() if j.stage == "expert" and j.experiment == "1")
    queue.finish(store, expert.id, None)  # a done job: never removed
    with pytest.raises(UserError, match="say which queued jobs to remove: job ids"):
        queue.dequeue(store, m)
    cli = CliRunner()
    for args, msg in ((["--job", str(expert.id)], f"job {expert.id} (expert sac exp 1 seed 0 (lockstep)) is done"),
                      (["--job", "999"], "no job 999"), ([], "say which queued jobs"),
                      (["--stages", "imitate,train"], "unknown stage(s) train"), (["--exp", "99"], "99"),
                      (["--job", "x"], "--job must be comma-separated integers")):
        r = cli.invoke(app, ["--results", str(results), "dequeue", *args])
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
    r = cli.invoke(app, ["--results", str(results), "dequeue", "--exp", "2", "--stages", "imitate", "--dry-run"])
    assert r.exit_code == 0 and "would remove" in r.output and len(queue.jobs(store)) == len(before)
    r = cli.invoke(app, ["--results", str(results), "dequeue", "--exp", "2", "--stages", "imitate"])
    assert r.exit_code == 0, r.output
    gone = set(before) - {j.id for j in queue.jobs(store)}
    # exp 2's learner and exactly its evaluation; exp 1's learner, exp 2's expert and rollout stay
    assert sorted(before[i].label for i in gone) == ["evaluate gail-sac exp 2 seed 0 (lockstep)",
                                                     "gail-sac exp 2 seed 0 (lockstep)"]
    assert f"{len(gone)} job(s) removed" in r.output
    con = sqlite3.connect(store.results_dir / "capctl.db")
    assert not [d for d in con.execute("select job_id, depends_on from job_deps") if set(d) & gone]
    r = cli.invoke(app, ["--results", str(results), "dequeue", "--exp", "2", "--stages", "imitate"])
    assert r.exit_code == 0 and "nothing to remove" in r.output
    again = queue.expand(store, m, experiments=["1", "2"], profile="smoke", trainer="lockstep")
    assert again.created == len(gone)
    assert {j.key for j in queue.jobs(store)} == {j.key for j in before.values()}


def test_local_pool_reaps_every_worker_and_says_how_each_died(store):
    procs = queue.start_workers([sys.executable, "-c", "import sys; sys.exit(3)"], 2)
    ticks: list[int] = []
    queue.wait_workers(procs, on_tick=lambda: ticks.append(1), poll_s=0.01)
    died, handed = queue.reap_workers(store, procs, 120.0)
    assert [p.returncode for p in procs] == [3, 3]
    assert len(died) == 2 and all(d.endswith("died (exit code 3)") for d in died) and handed == []


def test_local_pool_stops_its_workers_with_sigterm_on_ctrl_c():
    procs = queue.start_workers([sys.executable, "-c", "import time; time.sleep(60)"], 2)

    def ctrl_c() -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        queue.wait_workers(procs, on_tick=ctrl_c)
    assert [p.returncode for p in procs] == [-signal.SIGTERM] * 2


# ------------------------------------------------------------------------------------ capctl run's display
def test_run_piped_prints_the_workers_lines_and_the_status_as_before(results, store):
    """``capctl run`` with stdout not a terminal: no live display, the workers' start/done lines (stderr)
    and the final queue table (stdout), as before the live display."""
    jid, _ = queue.add_job(store, "evaluate", "1", "evaluate pd exp 1", {"exp": "1", "profile": "smoke",
                                                                         "controller": "pd"})
    env = {**os.environ, "CAPCTL_RESULTS": str(results), "PYTHONUNBUFFERED": "1"}
    env.pop("CAPCTL_DB", None)
    r = subprocess.run([sys.executable, "-m", "capctl", "run", "--workers", "1"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"start job {jid} evaluate pd exp 1" in r.stderr and f"done job {jid} evaluate pd exp 1 run 1" in r.stderr
    assert "idle, 1 job(s) done" in r.stderr
    assert "queue" in r.stdout and "evaluate" in r.stdout and "jobs 1/1 done" not in r.stdout + r.stderr
    assert "\x1b[" not in r.stdout + r.stderr  # no cursor movement: plain lines


def test_status_shows_a_running_jobs_steps_rate_and_eta_from_its_checkpoints(results, store):
    """``capctl status`` (one look, no second heartbeat to measure between): a running job's run, its
    steps of its total, its rate over the window from its second-newest checkpoint to its heartbeat,
    never reaching back across a stop (the window starts no earlier than its job's claim), and
    when it will be done."""
    from datetime import timedelta

    from sqlalchemy import update

    from capctl.store.db import utcnow
    from capctl.store.models import Artifact, Job, Run

    exp = repo.ensure_experiment(store, "1", 1, "", "baseline", [])
    jid, _ = queue.add_job(store, "expert", "1", "expert sac exp 1 seed 0", {"exp": "1", "seed": 0})
    rid = repo.create_run(store, name="r", kind="expert", experiment_id=exp, config={"seed": 0}, versions={},
                          git_commit=None, seed=0, total_timesteps=100_000)
    now = utcnow()
    results.mkdir(exist_ok=True)
    for step, age_s in ((10_000, 4000), (20_000, 200), (30_000, 100)):  # a long stop, then 100 steps/s
        f = results / f"ck{step}.zip"
        f.write_bytes(b"x")
        aid = repo.add_artifact(store, rid, "checkpoint", f, step=step)
        with store.session() as s:
            s.execute(update(Artifact).where(Artifact.id == aid).values(created_at=now - timedelta(seconds=age_s)))

    def status(claimed_s_ago: float) -> tuple[int, int]:
        with store.session() as s:
            s.execute(update(Run).where(Run.id == rid).values(timesteps_done=35_000,
                                                              heartbeat_at=now - timedelta(seconds=50)))
            s.execute(update(Job).where(Job.id == jid).values(
                status="running", worker=repo.process_name(), heartbeat_at=utcnow(),
                claimed_at=now - timedelta(seconds=claimed_s_ago)))
        r = CliRunner().invoke(app, ["--results", str(results), "status"])
        assert r.exit_code == 0, r.output
        out = " ".join(r.output.split())
        m = re.search(rf"running job {jid} .*; run {rid}: 35,000/100,000 steps, (\d+) steps/s, "
                      r"done in (\d+):(\d\d):(\d\d)", out)
        assert m, out
        return int(m[1]), 3600 * int(m[2]) + 60 * int(m[3]) + int(m[4])

    # claimed before both newest checkpoints: 15,000 steps in the 150 s from the one at 20,000
    assert status(300) == (100, 650)
    # and the training left is that job's 65,000 steps, at its rate
    r = CliRunner().invoke(app, ["--results", str(results), "status"])
    assert ("training left: 65,000 expert steps (1 job(s)); at the rate the 1 running job(s) train now, 100 "
            "steps/s together, about 0.2 h") in " ".join(r.output.split()), r.output
    # claimed (resumed from 30,000) after the newest checkpoint: 5,000 steps in the 40 s since the claim
    assert status(90) == (125, 520)


def test_the_live_display_shows_each_running_job_from_the_database(store):
    """The display's content, from a real database: jobs done / total, and each running job's worker,
    label, its run's steps of its total, the steps/s between two heartbeats and the ETA, at 80 columns."""
    from datetime import timedelta

    from rich.console import Console
    from sqlalchemy import update

    from capctl.cli.queue import run_display
    from capctl.store.models import Job, Run

    exp = repo.ensure_experiment(store, "1", 1, "", "baseline", [])
    worker = repo.process_name()
    ids = {}
    for label, seed in (("expert sac exp 1 seed 0", 0), ("expert sac exp 1 seed 1", 1), ("queued one", 2)):
        ids[label], _ = queue.add_job(store, "expert", "1", label, {"exp": "1", "seed": seed})
    done_run = repo.create_run(store, name="done", kind="expert", experiment_id=exp, config={"n": 0}, versions={},
                               git_commit=None, seed=0)
    repo.finish_run(store, done_run, 600)
    runs = {seed: repo.create_run(store, name=f"r{seed}", kind="expert", experiment_id=exp, config={"seed": seed},
                                  versions={}, git_commit=None, seed=seed, total_timesteps=6000) for seed in (0, 1)}
    with store.session() as s:  # seed 0's and seed 1's jobs run in this process's worker; the first is done
        s.execute(update(Job).where(Job.id.in_([ids["expert sac exp 1 seed 0"], ids["expert sac exp 1 seed 1"]]))
                  .values(status="running", worker=worker))
    t0 = repo.get_run(store, runs[0]).started_at

    def beat(run_id: int, steps: int, at_s: float) -> None:
        with store.session() as s:
            s.execute(update(Run).where(Run.id == run_id).values(timesteps_done=steps,
                                                                 heartbeat_at=t0 + timedelta(seconds=at_s)))

    beat(runs[0], 1000, 10.0)  # 100 steps/s since it started
    meter = queue.ProgressMeter()
    first = meter.sample(store)
    assert first.counts == {"running": 2, "queued": 1} and first.total == 3
    p0 = next(p for p in first.running if p.run_id == runs[0])
    assert p0.steps == 1000 and p0.total == 6000 and p0.steps_per_s == pytest.approx(100.0)
    assert p0.eta_s == pytest.approx(50.0)
    beat(runs[0], 1600, 12.0)  # 300 steps/s between the two heartbeats seen
    beat(runs[1], 0, 1.0)
    second = meter.sample(store)
    p0 = next(p for p in second.running if p.run_id == runs[0])
    assert p0.steps_per_s == pytest.approx(300.0) and p0.eta_s == pytest.approx(4400 / 300)
    p1 = next(p for p in second.running if p.job_id == ids["expert sac exp 1 seed 1"])
    assert p1.run_id == runs[1] and p1.steps == 0 and p1.steps_per_s is None and p1.eta_s is None
    con = Console(width=80, record=True, color_system=None)
    con.print(run_display(second, 83.0))
    text = con.export_text()
    assert all(len(line) <= 80 for line in text.splitlines()), text
    assert text.splitlines()[0] == "jobs 0/3 done, 2 running, 1 queued, 0 failed  (0:01:23 elapsed)", text
    row0 = next(line for line in text.splitlines() if "seed 0" in line)
    assert row0.split() == [worker, "expert", "sac", "exp", "1", "seed", "0", "1,600/6,000", "300", "0:00:15"], text
    row1 = next(line for line in text.splitlines() if "seed 1" in line)
    assert row1.split()[-3:] == ["0/6,000", "-", "-"], text


def test_a_ppo_learner_job_trains_at_least_one_round_and_runs(store):
    """A profile whose budget is shorter than one PPO rollout (smoke's 600 steps against PPO's 2048) queues
    the GAIL-PPO learner with one round's budget, as the report's command for that row says, and the job
    then trains (before session 20 it failed three attempts: "less than one GAIL round"); at the quick
    profile the job names no budget (the key it always had)."""
    m = load_matrix()
    queue.expand(store, m, experiments=["1"], profile="quick", ablations=["learner"], stages=["imitate"])
    (quick,) = [j for j in queue.jobs(store) if j.spec.get("learner") == "ppo"]
    assert "timesteps" not in quick.spec and quick.label == "gail-ppo exp 1 seed 0"
    queue.dequeue(store, m, job_ids=[j.id for j in queue.jobs(store)])
    queue.expand(store, m, experiments=["1"], profile="smoke", ablations=["learner"],
                 stages=["expert", "rollout", "imitate"])
    (ppo,) = [j for j in queue.jobs(store) if j.spec.get("learner") == "ppo"]
    n_steps = m.algorithm("ppo").n_steps
    assert ppo.spec["timesteps"] == n_steps > m.profile("smoke").timesteps
    assert ppo.label == f"gail-ppo exp 1 seed 0 ({n_steps} steps)"
    assert queue.work(store, m, worker="t", poll_s=0.05) == 4  # expert, rollout, GAIL-SAC, GAIL-PPO
    assert {j.status for j in queue.jobs(store)} == {"done"}
    learner = repo.get_run(store, next(j for j in queue.jobs(store) if j.id == ppo.id).run_id)
    assert learner.status == "finished" and learner.config["total_timesteps"] == n_steps


def test_queue_timesteps_overrides_the_experts_budget_as_runs_of_their_own(store, results):
    """``capctl queue --timesteps N``: expert jobs of that budget (its own config: beside the profile's,
    never in place of it) that train and are evaluated; the learners keep the profile's budget."""
    m = load_matrix()
    r = CliRunner().invoke(app, ["--results", str(results), "queue", "--exp", "1", "--stages",
                                 "expert,rollout,imitate", "--timesteps", "400", "--profile", "smoke"])
    assert r.exit_code == 0 and "3 new job(s) queued" in r.output, r.output
    by = {j.stage: j for j in queue.jobs(store)}
    assert by["expert"].spec["timesteps"] == 400 and by["expert"].label == "expert sac exp 1 seed 0 (400 steps)"
    assert "timesteps" not in by["imitate"].spec  # the learner trains the profile's budget
    plain = queue.expand(store, m, experiments=["1"], stages=["expert"], profile="smoke")
    assert plain.created == 1  # the profile's own expert is another job
    queue.dequeue(store, m, job_ids=plain.jobs)
    assert queue.work(store, m, worker="t", poll_s=0.05) == 3
    runs = {r.kind: r for r in repo.list_runs(store)}
    assert runs["expert"].config["total_timesteps"] == 400 and runs["expert"].timesteps_done == 400
    assert runs["learner"].config["total_timesteps"] == m.profile("smoke").timesteps
    assert repo.config_hash(runs["expert"].config) == repo.config_hash(
        pipeline.expert_config(m, "1", "sac", None, 0, "smoke", 400))
    for bad, msg in ((["--timesteps", "0"], "--timesteps must be > 0"),
                     (["--missing", "--table", "2", "--timesteps", "400"], "--timesteps goes without --missing")):
        r = CliRunner().invoke(app, ["--results", str(results), "queue", "--exp", "1", "--profile", "smoke", *bad])
        assert r.exit_code == 2 and msg in r.output, r.output


def test_status_names_the_jobs_a_free_worker_takes_next_in_its_order(store, results):
    """``capctl status`` says which ready jobs come next, in the order ``claim`` takes them (the short
    stages first, then the oldest), and how many more are queued; ``claim`` takes the first named."""
    exp_job, _ = queue.add_job(store, "expert", "1", "expert sac exp 1 seed 0",
                               {"exp": "1", "algo": "sac", "reward": None, "seed": 0, "profile": "smoke"})
    dep, _ = queue.add_job(store, "evaluate", "1", "evaluate expert sac exp 1 seed 0",
                           {"exp": "1", "profile": "smoke", "of": "dependency"}, deps=[exp_job])
    pd_job, _ = queue.add_job(store, "evaluate", "1", "pd", {"exp": "1", "profile": "smoke", "controller": "pd",
                                                             "horizon_s": 1.0})
    assert queue.next_ready(store) == [pd_job, exp_job]  # the evaluation first, though queued later
    r = CliRunner().invoke(app, ["--results", str(results), "status"])
    assert r.exit_code == 0, r.output
    assert (f"next: job {pd_job} (pd), then job {exp_job} (expert sac exp 1 seed 0); 1 more queued"
            in " ".join(r.output.split())), r.output
    assert queue.claim(store, "w").id == pd_job
    assert queue.claim(store, "w").id == exp_job
    r = CliRunner().invoke(app, ["--results", str(results), "status"])
    assert "next: none ready; 1 queued job(s) wait for the running ones" in " ".join(r.output.split()), r.output


def test_a_budget_changed_under_done_jobs_queues_the_new_budgets_jobs_and_those_downstream(store, results, tmp_path):
    """An expert job's arguments hold no budget (the matrix says it when the job runs). After
    ``[profiles.P.experiment_timesteps]`` changes an experiment's budget, queuing again finds its done
    expert job of the old budget and supersedes it: the new budget's expert job, its evaluation and
    its rollout are queued (the rollout follows through its dependency), the old jobs and runs stay,
    and queuing under either matrix again adds nothing."""
    m = load_matrix()
    stages = ["expert", "rollout", "evaluate"]
    first = queue.expand(store, m, experiments=["1"], stages=stages, profile="smoke")
    assert first.created == 4  # pd evaluation, expert, its evaluation, rollout
    assert queue.work(store, m, worker="t", poll_s=0.05) == 4
    text = (ROOT / "experiments.toml").read_text()
    assert "[profiles.smoke]\n" in text
    own = tmp_path / "experiments.toml"
    own.write_text(text.replace("[profiles.smoke]\n",
                                '[profiles.smoke.experiment_timesteps]\n"1" = 800\n\n[profiles.smoke]\n', 1))
    shutil.copytree(ROOT / "models", tmp_path / "models")
    m800 = load_matrix(own)
    second = queue.expand(store, m800, experiments=["1"], stages=stages, profile="smoke")
    jobs = queue.jobs(store)
    new = [j for j in jobs if j.id not in first.jobs]
    assert second.created == 3 and sorted(j.stage for j in new) == ["evaluate", "expert", "rollout"]
    assert {j.status for j in new} == {"queued"} and {j.status for j in jobs if j.id in first.jobs} == {"done"}
    pd = [j.id for j in jobs if j.label == "evaluate pd exp 1"]
    assert pd == [j for j in second.jobs if j in first.jobs]  # PD's evaluation is what it was
    assert queue.work(store, m800, worker="t", poll_s=0.05) == 3
    experts = sorted((r.config["total_timesteps"], r.timesteps_done) for r in repo.list_runs(store, kind="expert"))
    assert experts == [(600, 600), (800, 800)]
    rollouts = repo.list_runs(store, kind="rollout")
    parents = {repo.get_run(store, r.parent_run_id).config["total_timesteps"] for r in rollouts}
    assert len(rollouts) == 2 and parents == {600, 800}  # each budget's expert rolled out
    assert queue.expand(store, m800, experiments=["1"], stages=stages, profile="smoke").created == 0
    assert queue.expand(store, m, experiments=["1"], stages=stages, profile="smoke").created == 0
