"""Issue 22: a killed worker's job resumes its run; run set-up failures, exit codes, settings, bad
paths, read-only and concurrently created databases.

The kill tests are real: worker processes SIGKILLed while they hold a job (``tests/recovery.py``),
recovered by a worker that lives on, or by one on another host name (``CAPCTL_HOST``).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest
from recovery import (
    ROOT,
    capctl,
    check_one_finished_run_per_config,
    check_resumed,
    kill_holder,
    stop,
    wait_for,
    worker,
)
from sqlalchemy import text, update
from typer.testing import CliRunner

from capctl import queue
from capctl.cli import app
from capctl.config import load_matrix
from capctl.errors import UserError
from capctl.store import queries, repo
from capctl.store.db import Store, utcnow
from capctl.store.models import SCHEMA_VERSION, Artifact, Job, Run, SchemaInfo

PIPELINE_RUNS = {"expert": 1, "rollout": 1, "learner": 1, "evaluation": 3}


def _cli(results: Path, *args: str):
    return CliRunner().invoke(app, ["--results", str(results), *args])


def _one_line_error(r, code: int = 2) -> str:
    assert r.exit_code == code, (r.exit_code, r.output, r.exception)
    lines = [line for line in r.output.strip().splitlines() if "ETA" not in line]  # but a progress bar
    assert len(lines) == 1 and lines[0].startswith("Error:"), r.output
    assert "Traceback" not in r.output
    return lines[0]


def _set(store: Store, model, row_id: int, **values) -> None:
    with store.session() as s:
        s.execute(update(model).where(model.id == row_id).values(**values))


def _fake_run(store: Store) -> int:
    eid = repo.ensure_experiment(store, "1", 1, "default", "d", [])
    return repo.create_run(store, name="r", kind="expert", experiment_id=eid, config={"k": 1}, versions={},
                           git_commit=None, seed=0, total_timesteps=10)


def _running_job(store: Store, worker_name: str, beat_age_s: float) -> int:
    jid, _ = queue.add_job(store, "evaluate", "1", "job", {"exp": "1", "controller": "pd", "profile": "smoke",
                                                           "horizon_s": 1.0 + len(queue.jobs(store))})
    _set(store, Job, jid, status="running", worker=worker_name, attempts=1,
         heartbeat_at=utcnow() - timedelta(seconds=beat_age_s))
    return jid


def _zombie() -> int:
    """A child process that has exited and is not reaped yet (what a pool that stops polling leaves)."""
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    wait_for(lambda: open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z", "a zombie", 10)
    return pid


# ------------------------------------------------------------------------------------ 1: recovery resumes
def test_handed_back_job_marks_the_dead_workers_run_stale(store):
    """Case 1's mechanism: the run's heartbeat is newer than the job's (it moves at checkpoints); the
    job is handed back, and its run must count as dead with it, so that the retry resumes it."""
    rid = _fake_run(store)
    _set(store, Run, rid, host="hosta", pid=4242, heartbeat_at=utcnow())  # fresh run heartbeat, other host
    jid = _running_job(store, "hosta:4242", beat_age_s=10)
    assert queue.requeue_stale(store, stale_after_s=5) == [jid]
    assert repo.get_run(store, rid).status == "stale"
    assert repo.find_run(store, repo.config_hash({"k": 1}), "expert", ["interrupted", "failed", "stale"]).id == rid
    assert queue.jobs(store)[0].status == "queued"


def _dead_expert_job(store: Store, results: Path, attempts: int, checkpoint_age_s: float | None) -> int:
    """An expert job of a dead worker (hosta:4242, claimed 60 s ago, at ``attempts``) whose run saved
    a checkpoint ``checkpoint_age_s`` ago (None: none)."""
    eid = repo.ensure_experiment(store, "1", 1, "default", "d", [])
    rid = repo.create_run(store, name="r", kind="expert", experiment_id=eid, config={"k": 1}, versions={},
                          git_commit=None, seed=0, total_timesteps=10)
    _set(store, Run, rid, host="hosta", pid=4242, heartbeat_at=utcnow() - timedelta(seconds=30))
    if checkpoint_age_s is not None:
        (results / "ck.zip").write_bytes(b"weights")
        aid = repo.add_artifact(store, rid, "checkpoint", results / "ck.zip", step=5)
        _set(store, Artifact, aid, created_at=utcnow() - timedelta(seconds=checkpoint_age_s))
    jid, _ = queue.add_job(store, "expert", "1", "expert", {"exp": "1", "algo": "sac", "reward": None, "seed": 0,
                                                            "profile": "smoke"})
    now = utcnow()
    _set(store, Job, jid, status="running", worker="hosta:4242", attempts=attempts,
         claimed_at=now - timedelta(seconds=60), heartbeat_at=now - timedelta(seconds=30))
    return jid


@pytest.mark.parametrize("checkpoint_age_s, status, attempts", [
    (10, "queued", 2),      # it saved a checkpoint after its claim: the attempt is not counted
    (None, "failed", 3),    # none: its third attempt is spent
    (600, "failed", 3),     # only one from before its claim (the one it resumed from): counted
])
def test_a_dead_workers_attempt_counts_only_if_it_saved_no_checkpoint(results, store, checkpoint_age_s, status,
                                                                      attempts):
    """A job cut off at every session's end must not fail its third attempt while each attempt gets
    further: an attempt whose run checkpointed since the claim is handed back uncounted, even the
    last one; one that died before its first checkpoint counts, so a crash loop still ends."""
    jid = _dead_expert_job(store, results, attempts=3, checkpoint_age_s=checkpoint_age_s)
    r = _cli(results, "status", "--stale-after", "5")  # says so before the hand-back
    assert r.exit_code == 0, r.output
    said = re.search(rf"dead job {jid} .*attempt 3 of 3( not counted: run \d+ saved a checkpoint at step 5)?",
                     " ".join(r.output.split()))
    assert said and bool(said[1]) == (status == "queued"), r.output
    assert queue.requeue_stale(store, stale_after_s=5) == [jid]
    (job,) = queue.jobs(store)
    assert (job.status, job.attempts) == (status, attempts), job.error
    assert ("not counted" in job.error and "step 5" in job.error) == (status == "queued"), job.error
    assert repo.list_runs(store)[0].status == "stale"


def test_a_process_whose_run_another_process_resumed_stops_and_writes_nothing_more(results, store):
    """A worker paused past its stale-after (SIGSTOP, a lost network) has its job handed back, and the
    next attempt resumes the same run in another process. When the first one wakes it must not go on
    training that run beside the second: at its next heartbeat it stops (RunTakenOver), saves no
    checkpoint, and leaves the row (status, holder, curve) to the process that holds it now. Real
    training (smoke), the takeover by a real second process resuming the run's row."""
    from capctl import pipeline
    from capctl.errors import RunTakenOver

    m = load_matrix()
    took: list[int] = []

    def progress(n: int, total: int) -> None:
        if n >= 350 and not took:  # after the first checkpoint (300): another process resumes the run
            (rid,) = [r.id for r in repo.list_runs(store, kind="expert")]
            subprocess.run([sys.executable, "-c", "import sys; from capctl.store import repo; "
                            "from capctl.store.db import Store; "
                            "repo.reopen_run(Store(sys.argv[1], results_dir=sys.argv[2]), int(sys.argv[3]))",
                            store.url, str(results), str(rid)], check=True, cwd=ROOT)
            took.append(rid)

    with pytest.raises(RunTakenOver, match=r"held by another process now"):
        pipeline.train_expert(store, m, exp="1", profile="smoke", progress=progress)
    (run,) = repo.list_runs(store, kind="expert")
    assert took == [run.id] and run.status == "running" and run.pid != os.getpid()  # the other process's row
    steps = [a.step for a in repo.artifacts_of(store, run.id, "checkpoint")]
    assert steps == [300]  # the first process saved nothing after the takeover (smoke: 600 steps, every 300)
    assert not repo.artifacts_of(store, run.id, "model")
    assert not repo.heartbeat(store, run.id, 1, own=True)  # this process holds it no more
    assert repo.heartbeat(store, run.id, 1)  # a write that does not ask who holds it still lands


def test_a_paused_process_takes_its_stale_run_back_at_its_next_heartbeat_unless_its_job_was_handed_back(store):
    """A worker paused for a while (SIGSTOP for a CI run) shows its runs stale (``capctl runs`` marks
    a silent run so); the row still names it, so its next heartbeat sets the run running again. Once
    its job has been handed back the run is released (no process named), and the woken process's
    next heartbeat writes nothing and stops it, before any other process has resumed the run."""
    from capctl.errors import RunTakenOver
    from capctl.pipeline.runs import RunRecorder

    rid = _fake_run(store)
    _set(store, Run, rid, host=repo.this_host(), pid=os.getpid(), heartbeat_at=utcnow() - timedelta(minutes=10))
    assert repo.mark_stale_runs(store, stale_after_s=60) == [rid]
    assert repo.get_run(store, rid).status == "stale"
    RunRecorder(store, rid).heartbeat(7)  # woken: still its own
    run = repo.get_run(store, rid)
    assert (run.status, run.error, run.timesteps_done, run.pid) == ("running", None, 7, os.getpid())

    jid = _running_job(store, repo.process_name(), beat_age_s=600)  # paused past the job's stale-after
    assert queue.requeue_stale(store, stale_after_s=120) == [jid]  # another worker's claim hands it back
    run = repo.get_run(store, rid)
    assert run.status == "stale" and run.pid is None and repo.process_name() in run.error
    with pytest.raises(RunTakenOver, match="released, stale"):
        RunRecorder(store, rid).heartbeat(8)
    run = repo.get_run(store, rid)
    assert (run.status, run.timesteps_done) == ("stale", 7)  # nothing written
    assert repo.find_run(store, repo.config_hash({"k": 1}), "expert", ["interrupted", "failed", "stale"]).id == rid


def test_a_zombie_worker_is_dead_at_once(store):
    """On this host a worker whose process is gone (a zombie counts as gone) is dead without waiting."""
    pid = _zombie()
    try:
        jid = _running_job(store, repo.process_name(pid), beat_age_s=0)
        alive = _running_job(store, repo.process_name(), beat_age_s=0)  # this process: alive
        assert queue.requeue_stale(store, stale_after_s=120) == [jid]
        assert {j.id: j.status for j in queue.jobs(store)} == {jid: "queued", alive: "running"}
    finally:
        os.waitpid(pid, 0)


@pytest.mark.slow  # 30-50 s of real kills and recoveries: run with -m slow
def test_run_kills_expert_and_learner_workers_while_another_lives(results):
    """`capctl run --workers 3` on the smoke pipeline: the worker holding the expert job and then the
    one holding the learner job are SIGKILLed after a checkpoint; a worker that lives on resumes
    each run from its checkpoint (same run, curve kept); one finished run per config; exit 0."""
    # one host: a dead worker's job is handed back because its process is gone, not for its silence
    p = capctl(results, "run", "--exp", "1", "--profile", "smoke", "--workers", "3", "--no-table",
               "--heartbeat", "1", "--stale-after", "120")
    try:
        wait_for(lambda: (results / "capctl.db").exists(), "the database", procs=[p])
        store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
        wait_for(lambda: queue.jobs(store), "the queue", procs=[p])
        expert = kill_holder(store, "expert", procs=[p])
        learner = kill_holder(store, "imitate", procs=[p])
        out = p.communicate(timeout=900)[0].decode()
    finally:
        stop(p)
    assert p.returncode == 0, out
    check_resumed(store, expert)
    check_resumed(store, learner)
    check_one_finished_run_per_config(store, PIPELINE_RUNS)
    workers = {j.worker for j in queue.jobs(store)}
    assert all(re.fullmatch(rf"{re.escape(repo.this_host())}:\d+", w) for w in workers), workers
    finals = {j.id: j.worker for j in queue.jobs(store)}
    assert finals[expert["job"]] != expert["worker"] and finals[learner["job"]] != learner["worker"]  # survivors
    assert f"worker {expert['worker']} died (signal 9)" in out


@pytest.mark.slow  # 30-50 s of real kills and recoveries: run with -m slow
def test_smoke_pipeline_killed_and_recovered_on_two_hosts(results, store):
    """The issue's "done when": the expert's worker on host A is killed after a checkpoint, a worker
    on host B resumes it; the learner's worker on B is killed, one on A resumes it. Exactly one
    finished run per config, the killed runs' steps kept."""
    from recovery import two_host_recovery

    two_host_recovery(store, results)


# ------------------------------------------------------------------------------------ 2: --stale-after
def test_stale_after_below_the_heartbeat_is_refused(results, store):
    queue.add_job(store, "evaluate", "1", "pd", {"exp": "1", "profile": "smoke", "controller": "pd",
                                                 "horizon_s": 0.5})
    err = _one_line_error(_cli(results, "run", "--workers", "1", "--stale-after", "0"))
    assert "--stale-after 0 s is too short" in err and "at least 30 s" in err
    _one_line_error(_cli(results, "run", "--workers", "1", "--stale-after", "5", "--heartbeat", "2"))
    _one_line_error(_cli(results, "worker", "--stale-after", "10"))
    with pytest.raises(UserError, match="too short"):
        queue.work(store, load_matrix(), stale_after_s=1.0, heartbeat_s=10.0)
    assert [j.status for j in queue.jobs(store)] == ["queued"]  # nothing ran


# ------------------------------------------------------------------------------------ 3: set-up failures
def test_run_setup_failure_marks_the_run_failed(results, store):
    """An artifacts folder that cannot be made (``runs`` is a file): one line, exit 2, and the run row
    it had opened is failed with the error (not left running)."""
    results.mkdir(parents=True, exist_ok=True)
    (results / "runs").write_text("not a folder")
    err = _one_line_error(_cli(results, "train", "expert", "--exp", "1", "--profile", "smoke"))
    assert "runs" in err
    (run,) = repo.list_runs(store)
    assert run.status == "failed" and "runs" in run.error
    # the same in a worker: each attempt fails the one run (resumed), none is left running or orphaned
    queue.add_job(store, "expert", "1", "expert", {"exp": "1", "algo": "sac", "reward": None, "seed": 0,
                                                   "profile": "smoke"}, max_attempts=2)
    queue.work(store, load_matrix(), poll_s=0.05)
    (job,) = queue.jobs(store)
    assert job.status == "failed" and job.attempts == 2
    assert [(r.id, r.status) for r in repo.list_runs(store)] == [(run.id, "failed")]


def test_bad_seed_is_one_line_and_writes_no_run(results, store):
    _one_line_error(_cli(results, "train", "expert", "--exp", "1", "--profile", "smoke", "--seed", "-1"))
    assert repo.list_runs(store) == []


def _training_elsewhere(store: Store, cfg: dict, seed: int) -> tuple[int, subprocess.Popen]:
    """A running expert run of ``cfg`` held by a live process of this host (a sleeper, with a fresh
    heartbeat): (its id, the process, which the caller kills)."""
    eid = repo.ensure_experiment(store, "1", 1, "default", "d", [])
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    rid = repo.create_run(store, name="elsewhere", kind="expert", experiment_id=eid, config=cfg, versions={},
                          git_commit=None, seed=seed, total_timesteps=200)
    _set(store, Run, rid, pid=sleeper.pid)
    return rid, sleeper


def test_a_config_training_in_another_live_process_is_refused(results, store):
    """Two trainings of one config at once would be two runs of one identity racing for its rows:
    while a live process trains it (a running run with a fresh heartbeat, its pid alive), a second
    ``train`` is refused in one line with nothing written; once that process is gone the run is
    stale, and a fresh ``train`` is not blocked by it."""
    from capctl import pipeline

    m = load_matrix()
    cfg = pipeline.expert_config(m, "1", "sac", None, 41, "smoke", 200, None)  # what the command below trains
    rid, sleeper = _training_elsewhere(store, cfg, 41)
    try:
        args = ("train", "expert", "--exp", "1", "--profile", "smoke", "--seed", "41", "--timesteps", "200")
        line = _one_line_error(_cli(results, *args))
        assert f"run {rid} (elsewhere) of this config is already training, in process {sleeper.pid}" in line
        assert [r.id for r in repo.list_runs(store)] == [rid]
    finally:
        sleeper.kill()
        sleeper.wait()
    r = _cli(results, *args)  # the owner is gone: its run is marked stale, a fresh run may start
    assert r.exit_code == 0, r.output
    assert repo.get_run(store, rid).status == "stale" and len(repo.list_runs(store, kind="expert")) == 2


def test_a_run_whose_process_died_after_the_resume_decision_is_not_replaced_by_a_second(results, store):
    """The pipeline marks dead runs stale once, then decides whether to resume; a process that dies
    after that (here: gone, its run still marked running) must not make ``start_run`` mark it stale and
    open a second run of its config beside it (the queue asked for its resume: CI once saw that race
    end in a second run). It is refused as training elsewhere, and the queue's next claim resumes it."""
    from capctl import pipeline
    from capctl.errors import TrainingElsewhere
    from capctl.pipeline.runs import start_run

    m = load_matrix()
    cfg = pipeline.expert_config(m, "1", "sac", None, 44, "smoke", 200, None)
    rid, sleeper = _training_elsewhere(store, cfg, 44)
    sleeper.kill()
    sleeper.wait()  # gone, as after the caller's liveness check
    with pytest.raises(TrainingElsewhere, match=f"run {rid} "):
        start_run(store, m.experiment("1"), name="second", kind="expert", config=cfg, seed=44)
    assert [r.id for r in repo.list_runs(store)] == [rid]
    out = pipeline.train_expert(store, m, exp="1", seed=44, profile="smoke", timesteps=200, resume="auto")  # next claim
    assert out.run_id == rid and repo.get_run(store, rid).status == "finished"


def test_a_queued_job_whose_config_trains_elsewhere_waits_uncounted_then_makes_its_run(results, store):
    """A worker that claims a job whose config a live process is training (a ``capctl train`` or
    ``imitate`` beside the queue) hands it back without counting an attempt and leaves it for
    ``defer_s`` while it runs other jobs; once that process is gone, the job makes its run (here:
    resumes the stale one). Before, such a job failed its three attempts within seconds."""
    import threading

    from capctl import pipeline

    m = load_matrix()
    cfg = pipeline.expert_config(m, "1", "sac", None, 43, "smoke", 200, None)  # what the job trains
    rid, sleeper = _training_elsewhere(store, cfg, 43)
    try:
        job, _ = queue.add_job(store, "expert", "1", "expert sac exp 1 seed 43",
                               {"exp": "1", "algo": "sac", "reward": None, "seed": 43, "profile": "smoke",
                                "timesteps": 200}, max_attempts=2)
        pd, _ = queue.add_job(store, "evaluate", "1", "evaluate pd exp 1",
                              {"exp": "1", "profile": "smoke", "controller": "pd"})
        events: list[tuple[str, int, float]] = []
        t0 = time.monotonic()
        killer = threading.Timer(4.0, sleeper.kill)  # the other process ends while the job waits
        killer.start()
        done = queue.work(store, m, poll_s=0.2, defer_s=1.5,
                          on_event=lambda ev, j, msg: events.append((ev, j.id, time.monotonic() - t0)))
    finally:
        sleeper.kill()
        sleeper.wait()
    waits = [t for ev, j, t in events if ev == "wait" and j == job]
    assert len(waits) >= 2 and all(b - a >= 1.4 for a, b in zip(waits, waits[1:])), events  # left defer_s each time
    assert ("done", pd) in [(ev, j) for ev, j, _ in events]  # the other job ran meanwhile
    assert ("retry", job) not in [(ev, j) for ev, j, _ in events] and done == 2, events
    row = queue.jobs(store)
    j = next(x for x in row if x.id == job)
    assert j.status == "done" and j.attempts == 1 and j.run_id == rid  # no attempt spent waiting
    assert repo.get_run(store, rid).status == "finished"


# ------------------------------------------------------------------------------------ 3 and 4: learners
@pytest.fixture(scope="module")
def rollouts(tmp_path_factory) -> Path:
    """A results directory with a smoke expert of experiment 1 and its rollouts (copied per test)."""
    d = tmp_path_factory.mktemp("rollouts") / "results"
    assert _cli(d, "train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate").exit_code == 0
    assert _cli(d, "rollout", "--exp", "1").exit_code == 0
    return d


def test_learner_setup_failure_marks_the_run_failed(rollouts, results):
    """A learner that fails while being set up (``--timesteps`` below one GAIL round): one line, and
    its row is failed with the error (it was left running)."""
    shutil.copytree(rollouts, results)
    err = _one_line_error(_cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--timesteps", "100"))
    assert "less than one GAIL round" in err
    s = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    (bad,) = repo.list_runs(s, kind="learner")
    s.dispose()
    assert bad.status == "failed" and "less than one GAIL round" in bad.error


def test_runs_resume_continues_an_interrupted_run_by_its_id_as_itself(rollouts, results, tmp_path):
    """``capctl runs resume ID``: an interrupted expert or learner continues from its newest checkpoint
    with the arguments its config records (its exp, seed, budget, trainer, rollouts), as the same run,
    the resume in its curve; what cannot be resumed as itself is refused in one line, nothing written."""
    shutil.copytree(rollouts, results)
    store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    r = _cli(results, "imitate", "--exp", "1", "--profile", "smoke", "--timesteps", "600", "--seed", "3",
             "--trainer", "lockstep-sb3adam", "--no-evaluate")
    assert r.exit_code == 0, r.output
    (expert,) = repo.list_runs(store, kind="expert")
    (learner,) = repo.list_runs(store, kind="learner")
    for run in (expert, learner):
        _set(store, Run, run.id, status="interrupted")
    r = _cli(results, "runs", "resume", str(learner.id), "--no-evaluate")
    assert r.exit_code == 0, r.output
    assert f"run {learner.id} finished: 600 steps" in r.output
    again = repo.get_run(store, learner.id)
    assert again.status == "finished" and again.config_hash == learner.config_hash
    assert [x.id for x in repo.list_runs(store, kind="learner")] == [learner.id]  # no second run
    assert queries.resumes(store, learner.id) == [400]  # from its newest checkpoint, on the record
    # an expert whose config the matrix in use no longer makes is refused, nothing written
    toml = tmp_path / "changed.toml"
    changed = '[profiles.smoke]\nmodel_selection = "best_validation"\n'  # what a smoke expert records changes
    toml.write_text((ROOT / "experiments.toml").read_text().replace("[profiles.smoke]\n", changed, 1))
    shutil.copytree(ROOT / "models", tmp_path / "models")

    def rows():
        con = sqlite3.connect(results / "capctl.db")
        try:
            return [con.execute(f"select count(*) from {t}").fetchone() for t in ("runs", "metrics", "artifacts")], \
                con.execute("select id, status from runs order by id").fetchall()
        finally:
            con.close()

    before = rows()
    r = CliRunner().invoke(app, ["--experiments", str(toml), "--results", str(results), "runs", "resume",
                                 str(expert.id)])
    line = _one_line_error(r)
    assert f"run {expert.id} is not what its arguments make now" in line, line
    assert rows() == before
    r = _cli(results, "runs", "resume", str(expert.id), "--no-evaluate")  # with the matrix it started with
    assert r.exit_code == 0, r.output
    assert repo.get_run(store, expert.id).status == "finished"
    for rid, msg in ((expert.id, "is finished: nothing to resume"), (999, "run 999 is not in"),
                     (next(x.id for x in repo.list_runs(store, kind="rollout")), "is a rollout run")):
        assert msg in _one_line_error(_cli(results, "runs", "resume", str(rid))), msg
    store.dispose()


def test_imitate_resume_falls_back_to_the_previous_checkpoint_or_afresh(rollouts, results):
    """``imitate --resume`` with its newest checkpoint corrupted continues from the one before, and with
    none left starts afresh, saying so (as ``train expert --resume``), instead of failing every retry."""
    shutil.copytree(rollouts, results)
    store = Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results)
    args = ["imitate", "--exp", "1", "--profile", "smoke", "--timesteps", "1000", "--no-evaluate"]
    r = _cli(results, *args)
    assert r.exit_code == 0, r.output
    (run,) = repo.list_runs(store, kind="learner")
    ckpts = {int(a.step): a for a in repo.artifacts_of(store, run.id, "checkpoint")}
    assert sorted(ckpts) == [400, 800]
    _set(store, Run, run.id, status="interrupted")
    (results / ckpts[800].path).write_bytes(b"corrupt")
    r = _cli(results, *args, "--resume")
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "skipping checkpoint at step 800" in out and "changed since it was recorded" in out
    again = repo.get_run(store, run.id)
    assert again.status == "finished" and again.timesteps_done == 1000
    # every checkpoint corrupted: afresh, with a message
    _set(store, Run, run.id, status="interrupted")
    for a in repo.artifacts_of(store, run.id, "checkpoint"):
        (results / a.path).write_bytes(b"corrupt")
    r = _cli(results, *args, "--resume")
    assert r.exit_code == 0, r.output
    assert "no usable checkpoint, restarting from scratch" in " ".join(r.output.split())
    assert repo.get_run(store, run.id).status == "finished"
    assert [x.id for x in repo.list_runs(store, kind="learner")] == [run.id]  # no second run
    store.dispose()


# ------------------------------------------------------------------------------------ 5: capctl run, status, SIGTERM
def test_run_exits_nonzero_when_a_job_failed(results, store):
    queue.add_job(store, "expert", "1", "bad expert", {"exp": "1", "algo": "ppo", "reward": None, "seed": 0,
                                                       "profile": "smoke"}, max_attempts=1)
    r = _cli(results, "run", "--workers", "1", "--no-table")
    assert r.exit_code == 1, r.output
    out = " ".join(r.output.split())
    assert "Error: 1 job(s) failed" in out and "ppo is a learner ablation" in out


def test_run_refuses_settings_under_which_nothing_runs(results):
    assert "--workers must be >= 0" in _one_line_error(_cli(results, "run", "--workers", "-1"))
    r = CliRunner().invoke(app, ["--db", "sqlite://", "run", "--workers", "2"])
    assert "in-memory database" in _one_line_error(r)
    r = CliRunner().invoke(app, ["--db", "sqlite:///:memory:", "worker"])
    assert "in-memory database" in _one_line_error(r)


def test_run_whose_only_worker_is_killed_exits_nonzero_and_hands_the_job_back(results, store):
    queue.add_job(store, "expert", "1", "expert", {"exp": "1", "algo": "sac", "reward": None, "seed": 3,
                                                   "profile": "smoke"})
    p = capctl(results, "run", "--workers", "1", "--no-table")
    try:
        kill_holder(store, "expert", procs=[p])
        out = p.communicate(timeout=120)[0].decode()
    finally:
        stop(p)
    assert p.returncode == 1, out
    assert "left queued" in out and "handed back" in out
    (job,) = queue.jobs(store)
    assert job.status == "queued" and job.worker is None
    assert job.attempts == 0 and "not counted" in job.error, (job.attempts, job.error)  # it had checkpointed
    assert repo.list_runs(store)[0].status == "stale"  # and the next attempt resumes it


def test_status_shows_dead_workers_and_when_jobs_are_handed_back(results, store):
    pid = _zombie()
    try:
        dead = _running_job(store, repo.process_name(pid), beat_age_s=0)
        live = _running_job(store, "elsewhere:12", beat_age_s=30)
        r = _cli(results, "status")
    finally:
        os.waitpid(pid, 0)
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert re.search(rf"dead job {dead} .*process {pid} on {re.escape(repo.this_host())} is gone.*handed back"
                     r".*attempt 1 of 3(?! not counted)", out)
    m = re.search(rf"running job {live} .*worker elsewhere:12.*heartbeat (\d+) s ago; handed back if it stays "
                  r"silent for (\d+) s more", out)
    assert m and int(m[1]) >= 30 and int(m[1]) + int(m[2]) == 120, out


def test_sigterm_hands_the_job_back_at_once(results, store):
    queue.add_job(store, "expert", "1", "expert", {"exp": "1", "algo": "sac", "reward": None, "seed": 4,
                                                   "profile": "smoke"})
    w = worker(results)
    try:
        job = wait_for(lambda: next((j for j in queue.jobs(store) if j.status == "running"
                                     and any(r.status == "running" for r in repo.list_runs(store))), None),
                       "the job to start", procs=[w])
        assert job.worker == repo.process_name(w.pid)
        w.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        out = w.communicate(timeout=30)[0].decode()
        took = time.monotonic() - t0
    finally:
        stop(w)
    assert w.returncode == 130, out
    assert took < 15, took
    (job,) = queue.jobs(store)
    assert job.status == "queued" and job.attempts == 0 and "stopped" in job.error
    assert repo.list_runs(store)[0].status == "interrupted"


def test_ctrl_c_between_the_claim_and_the_start_hands_the_claimed_jobs_back(store):
    """Ctrl-C (or SIGTERM, unwound as Ctrl-C) while a worker has claimed a lockstep group but not yet
    started it (here: as it announces the start) hands every job of the group back uncounted. Until
    session 29 they stayed running under a worker that had gone, until a later claim found it dead
    and requeued them with the attempt counted."""
    m = load_matrix()
    queue.expand(store, m, experiments=["1"], stages=["expert"], profile="smoke", seeds=[0, 1],
                 trainer="lockstep", timesteps=200)

    def ctrl_c(ev, job, msg):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        queue.work(store, m, worker="w", lockstep=2, on_event=ctrl_c)
    jobs_now = [j for j in queue.jobs(store) if j.stage == "expert"]
    assert [(j.status, j.attempts, j.worker) for j in jobs_now] == [("queued", 0, None)] * 2, jobs_now
    assert all("before the job started" in j.error for j in jobs_now)
    assert repo.list_runs(store) == []  # nothing was trained


def test_sigterm_of_capctl_run_stops_its_workers_and_hands_their_jobs_back(results, store):
    """``kill`` of the pool (``capctl run``), not of its workers: it stops every worker with SIGTERM,
    so each hands its job back and marks its run interrupted, and no worker is left training. (Two
    expert jobs of 100k steps, one per worker: a smoke expert of the matrix could finish inside the
    window between the test seeing it run and the signal arriving, on a loaded machine: session 20.)"""
    for seed in (4, 5):
        queue.add_job(store, "expert", "1", f"expert seed {seed}", {"exp": "1", "algo": "sac", "reward": None,
                                                                   "seed": seed, "profile": "smoke",
                                                                   "timesteps": 100_000})
    p = capctl(results, "run", "--workers", "2", "--no-table")
    try:
        running = wait_for(lambda: (lambda js: js if len(js) == 2 else None)(
            [j for j in queue.jobs(store) if j.status == "running"
             and sum(r.status == "running" for r in repo.list_runs(store, kind="expert")) == 2]),
            "both expert jobs to start", procs=[p])
        pids = {int(repo.parse_process(j.worker)[1]) for j in running}
        assert len(pids) == 2  # one job per worker
        p.send_signal(signal.SIGTERM)
        out = p.communicate(timeout=60)[0].decode()
    finally:
        stop(p)
    assert p.returncode == 130 and "stopped: every worker handed its job back" in " ".join(out.split()), out
    for pid in pids:  # every worker has exited (and been reaped by the pool)
        wait_for(lambda pid=pid: not os.path.exists(f"/proc/{pid}"), f"worker {pid} to exit", timeout=30)
    jobs_now = queue.jobs(store)
    assert [(j.status, j.attempts) for j in jobs_now] == [("queued", 0), ("queued", 0)], (
        [(j.status, j.attempts, j.error) for j in jobs_now], out)
    assert [r.status for r in repo.list_runs(store, kind="expert")] == ["interrupted", "interrupted"]


# ------------------------------------------------------------------------------------ 6: numbers on the CLI
@pytest.mark.parametrize("value", ["inf", "nan", "-inf"])
def test_cli_float_options_refuse_inf_and_nan(results, value):
    err = _one_line_error(_cli(results, "evaluate", "--exp", "1", "--controller", "pd", "--horizon", value))
    assert "--horizon must be" in err  # a finite number (of seconds > 0)
    _one_line_error(_cli(results, "run", "--stale-after", value))
    assert not (results / "capctl.db").exists() or not repo.list_runs(Store(
        f"sqlite:///{results / 'capctl.db'}", results_dir=results))


# ------------------------------------------------------------------------------------ 7: bad paths
def test_bad_paths_are_one_line(tmp_path, results):
    text = tmp_path / "notes.txt"
    text.write_text("not a database\n" * 100)
    assert "is not a SQLite database" in _one_line_error(CliRunner().invoke(app, ["--db", f"sqlite:///{text}",
                                                                                  "runs"]))
    assert "is a file, not a directory" in _one_line_error(_cli(text, "runs"))
    # a truncated database
    Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results).dispose()
    assert _cli(results, "experiments").exit_code == 0
    con = sqlite3.connect(results / "capctl.db")
    con.execute("create table pad(x)")
    con.executemany("insert into pad values (?)", [("x" * 1000,)] * 200)
    con.commit()
    con.close()
    size = (results / "capctl.db").stat().st_size
    os.truncate(results / "capctl.db", size // 2)
    for cmd in (["runs"], ["status"], ["train", "expert", "--exp", "1", "--profile", "smoke"]):
        assert "truncated" in _one_line_error(_cli(results, *cmd))


# ------------------------------------------------------------------------------------ 8: read-only databases
def _unshare_ok() -> bool:
    if shutil.which("unshare") is None or os.geteuid() != 0:
        return False
    return subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _unshare_ok(), reason="needs unshare -m (root) for a read-only bind mount")
@pytest.mark.slow  # 21 s on CI: a read-only bind mount (unshare -m) and eleven CLI processes
def test_read_only_results_are_readable_by_every_reading_command(tmp_path, results):
    """Results (and a bundle, read in place) on a read-only mount: runs, status, report, plot and
    experiments read them; a command that writes says so in one line."""
    r = _cli(results, "train", "expert", "--exp", "1", "--profile", "smoke")
    assert r.exit_code == 0, r.output
    assert _cli(results, "evaluate", "--run", "1", "--no-plot").exit_code == 0
    bundle = tmp_path / "bundle"
    r = _cli(results, "export", "--out", str(bundle), "--profile", "smoke")
    assert r.exit_code == 0, r.output
    before = {p: p.read_bytes() for p in (results / "capctl.db", bundle / "capctl.db")}
    figs = tmp_path / "figs"
    cap = f"{sys.executable} -m capctl"
    script = "\n".join([
        "set -u",
        f"for d in {results} {bundle}; do mount --bind $d $d && mount -o remount,ro,bind $d $d || exit 99; done",
        f"for d in {results} {bundle}; do",
        f"  {cap} --results $d runs >/dev/null 2>&1; echo \"runs $?\"",
        f"  {cap} --results $d status >/dev/null 2>&1; echo \"status $?\"",
        f"  {cap} --results $d experiments >/dev/null 2>&1; echo \"experiments $?\"",
        f"  {cap} --results $d report --baseline --exp 1 --profile smoke 2>&1 | grep -c expert; ",
        f"  {cap} --results $d plot trace --run 2 --out {figs} >/dev/null 2>&1; echo \"plot $?\"",
        "done",
        f"{cap} --results {results} evaluate --exp 1 --controller pd --profile smoke --no-plot 2>&1; echo \"write $?\"",
    ])
    out = subprocess.run(["unshare", "-m", "sh", "-c", script], cwd=ROOT, capture_output=True, text=True,
                         timeout=600, env={**os.environ, "CAPCTL_RESULTS": ""}).stdout
    lines = out.strip().splitlines()
    assert lines[:5] == lines[5:10] and lines[0:3] == ["runs 0", "status 0", "experiments 0"], out
    assert int(lines[3]) > 0 and lines[4] == "plot 0", out
    assert "is read-only: this command writes to it" in out and lines[-1] == "write 2", out
    assert sum("Error:" in line for line in lines) == 1 and "Traceback" not in out, out
    assert {p: p.read_bytes() for p in before} == before  # nothing changed


# ------------------------------------------------------------------------------------ 9: concurrent creation
def _create(d: str, go, q) -> None:
    go.wait()
    try:
        Store(f"sqlite:///{d}/capctl.db", results_dir=d).dispose()
        q.put("ok")
    except Exception as exc:  # what the old code raised: table schema_info already exists
        q.put(repr(exc))


def test_two_commands_create_a_new_database_at_once(tmp_path):
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    for k in range(4):
        d = tmp_path / f"r{k}"
        go, q = ctx.Event(), ctx.Queue()
        procs = [ctx.Process(target=_create, args=(str(d), go, q)) for _ in range(5)]
        for p in procs:
            p.start()
        go.set()
        for p in procs:
            p.join(timeout=120)
        assert [q.get(timeout=5) for _ in procs] == ["ok"] * 5
        s = Store(f"sqlite:///{d}/capctl.db", results_dir=d)
        with s.session() as ss:
            assert [i.version for i in ss.query(SchemaInfo)] == [SCHEMA_VERSION]
        s.dispose()



def test_a_new_database_opens_while_another_process_holds_its_write_lock(tmp_path):
    """SQLite answers "database is locked" at once, without the busy timeout, to a connection that
    switches a new file to WAL while another holds its write lock: the race the test above loses
    about 1 time in 100 (CI, session 10). Held here on purpose for 1 s: the store waits, then opens."""
    import threading

    holder = sqlite3.connect(tmp_path / "capctl.db", check_same_thread=False, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    threading.Timer(1.0, lambda: holder.execute("COMMIT")).start()
    t0 = time.monotonic()
    s = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    assert time.monotonic() - t0 >= 0.9  # it waited for the holder rather than racing it
    with s.session() as ss:
        assert [i.version for i in ss.query(SchemaInfo)] == [SCHEMA_VERSION]
        assert ss.execute(text("PRAGMA journal_mode")).scalar() == "wal"
    s.dispose()
    holder.close()


# ------------------------------------------------------------------------------------ 10: docs
def test_docs_describe_the_schema_version_and_migrations(tmp_path):
    doc = (ROOT / "docs" / "results-db.md").read_text()
    assert "## Migrations" in doc
    assert f"version {SCHEMA_VERSION}" in doc and "Alembic migrations keyed" not in doc
    s = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    with s.session() as ss:
        ss.execute(update(SchemaInfo).values(version=SCHEMA_VERSION + 1))
    s.dispose()
    with pytest.raises(UserError, match=r"docs/results-db\.md, Migrations"):
        Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    queue_doc = (ROOT / "docs" / "queue.md").read_text()
    assert "host:pid" in queue_doc and "--heartbeat" in queue_doc
