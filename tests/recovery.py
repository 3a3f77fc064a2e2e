"""Helpers of the kill-and-recover tests (test_recovery.py, test_postgres.py): real worker processes,
killed with SIGKILL while they hold a job, and recovered by another worker, on this host name or
another (``CAPCTL_HOST``: the host name capctl records for runs and workers)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from sqlalchemy import select

from capctl import queue
from capctl.store import queries, repo
from capctl.store.db import Store
from capctl.store.models import Artifact, Job, Metric, Run

ROOT = Path(__file__).resolve().parents[1]
#: short enough for a test, long enough that a live worker on a loaded machine is never taken for dead
HEARTBEAT_S, STALE_AFTER_S = 1.0, 15.0
KIND = {"expert": "expert", "imitate": "learner"}


def capctl(results: Path, *args: str, db: str | None = None, host: str | None = None) -> subprocess.Popen:
    env = {**os.environ, "CAPCTL_RESULTS": str(results), "PYTHONUNBUFFERED": "1"}
    env.pop("CAPCTL_DB", None)
    env.pop("CAPCTL_HOST", None)
    if db:
        env["CAPCTL_DB"] = db
    if host:
        env["CAPCTL_HOST"] = host
    return subprocess.Popen([sys.executable, "-m", "capctl", *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)


def stop(*procs: subprocess.Popen) -> None:
    """Kill what a failed test left running (a `capctl run` with its workers: its process group)."""
    for p in procs:
        if p is not None and p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def worker(results: Path, db: str | None = None, host: str | None = None) -> subprocess.Popen:
    return capctl(results, "worker", "--heartbeat", str(HEARTBEAT_S), "--stale-after", str(STALE_AFTER_S), db=db,
                  host=host)


def wait_for(pred, what: str, timeout: float = 300.0, procs=()):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        got = pred()
        if got:
            return got
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"waiting for {what}: a process ended ({p.returncode}): "
                                     f"{p.stdout.read().decode()[-3000:]}")
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def kill_when(proc: subprocess.Popen, ready, what: str, timeout: float = 180.0) -> None:
    """SIGKILL ``proc`` once ``ready()`` holds (a checkpoint saved, say); it must not end first."""
    try:
        wait_for(ready, what, timeout, procs=(proc,))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        stop(proc)


def _held_run_with_checkpoint(store: Store, stage: str):
    """(job, run, newest checkpoint step) for a running job of ``stage`` whose worker's run has a checkpoint."""
    with store.session() as s:
        jobs = list(s.scalars(select(Job).where(Job.stage == stage, Job.status == "running")))
        for job in jobs:
            proc = repo.parse_process(job.worker)
            if proc is None:
                continue
            run = s.scalar(select(Run).where(Run.kind == KIND[stage], Run.status == "running",
                                             Run.host == proc[0], Run.pid == proc[1]))
            if run is None:
                continue
            step = s.scalar(select(Artifact.step).where(Artifact.run_id == run.id, Artifact.kind == "checkpoint")
                            .order_by(Artifact.step.desc()).limit(1))
            if step:
                return job, run, int(step)
    return None


def kill_holder(store: Store, stage: str, procs=()) -> dict:
    """Wait until a worker holds a job of ``stage`` whose run has checkpointed, SIGKILL that worker,
    and return what the recovery must keep: the run, its checkpoint step and its curve up to there."""
    job, run, step = wait_for(lambda: _held_run_with_checkpoint(store, stage), f"a {stage} checkpoint", procs=procs)
    _, pid = repo.parse_process(job.worker)
    os.kill(pid, signal.SIGKILL)
    time.sleep(0.3)
    with store.session() as s:
        kept = set(s.scalars(select(Metric.id).where(Metric.run_id == run.id, Metric.step <= step)))
        status = s.scalar(select(Run.status).where(Run.id == run.id))
    # running, or already marked stale by a worker that saw its process gone: not finished
    assert status in ("running", "stale"), f"run {run.id} ended ({status}) before the kill: the test lost its race"
    assert kept, "no curve before the checkpoint"
    return {"job": job.id, "run": run.id, "step": step, "kept": kept, "worker": job.worker, "pid": pid}


def check_resumed(store: Store, killed: dict) -> None:
    """The killed run went on, with the same id, from its checkpoint: finished, curve up to the
    checkpoint kept row for row, no step twice, and its job points at it."""
    r = repo.get_run(store, killed["run"])
    assert r.status == "finished" and r.timesteps_done == r.total_timesteps, (r.status, r.timesteps_done)
    with store.session() as s:
        ids = set(s.scalars(select(Metric.id).where(Metric.run_id == r.id)))
        job = s.get(Job, killed["job"])
    assert killed["kept"] <= ids, "the curve before the checkpoint was not kept"
    name = "train/episode_reward" if r.kind == "expert" else "train/true_episode_reward"
    steps = [st for st, _, _ in repo.metrics_of(store, r.id, name)]
    if steps:
        assert steps == sorted(steps) and len(steps) == len(set(steps)), steps
    # the killed attempt had checkpointed, so it is not counted: one attempt, the one that finished
    assert job.status == "done" and job.run_id == r.id and job.attempts == 1, (job.status, job.run_id, job.attempts)
    # its training clock went on from the checkpoint's seconds: the time the kill lost (after the
    # checkpoint, and until the job was handed back) is in neither
    clock = repo.metrics_of(store, r.id, queries.CLOCK_TRAIN)
    steps, secs = [st for st, _, _ in clock], [v for _, _, v in clock]
    assert killed["step"] in steps and steps[-1] == r.total_timesteps, (killed["step"], steps)
    assert steps == sorted(set(steps)) and all(b > a > 0 for a, b in zip(secs, secs[1:])), clock
    assert [st for st, _ in queries.run_clock(store, r.id)] == steps
    assert secs[-1] < (r.ended_at - r.started_at).total_seconds(), (secs, r.started_at, r.ended_at)


def check_one_finished_run_per_config(store: Store, expected: dict[str, int]) -> None:
    """Every run row of the database: one per config, and finished; ``expected``: how many per kind."""
    runs = repo.list_runs(store)
    per = Counter((r.kind, r.config_hash) for r in runs)
    assert all(n == 1 for n in per.values()), [(r.id, r.kind, r.status, r.host) for r in runs]
    assert {r.status for r in runs} == {"finished"}, [(r.id, r.kind, r.status, r.error) for r in runs]
    assert dict(Counter(r.kind for r in runs)) == expected
    assert {j.status for j in queue.jobs(store)} == {"done"}


def two_host_recovery(store: Store, results: Path, db: str | None = None) -> None:
    """The smoke pipeline of experiment 1 queued; a worker on host A is SIGKILLed holding the expert
    job after a checkpoint, a worker on host B resumes it and is SIGKILLed holding the learner job
    after a checkpoint, a worker on A resumes that: one finished run per config, steps kept."""
    from capctl.config import load_matrix

    queue.expand(store, load_matrix(), experiments=["1"], profile="smoke")
    a = b = a2 = None
    try:
        a = worker(results, db, host="hosta")
        expert = kill_holder(store, "expert", procs=[a])
        a.wait()
        # on another host only the silence of the job's heartbeat says it is dead: B waits for it
        b = worker(results, db, host="hostb")
        learner = kill_holder(store, "imitate", procs=[b])
        b.wait()
        a2 = worker(results, db, host="hosta")
        out = a2.communicate(timeout=900)[0].decode()
    finally:
        stop(a, b, a2)
    assert a2.returncode == 0, out
    check_resumed(store, expert)
    check_resumed(store, learner)
    check_one_finished_run_per_config(store, {"expert": 1, "rollout": 1, "learner": 1, "evaluation": 3})
    assert repo.get_run(store, expert["run"]).host == "hostb" and repo.get_run(store, learner["run"]).host == "hosta"
    assert expert["worker"].startswith("hosta:") and learner["worker"].startswith("hostb:")
