"""Running the queue's jobs as Ray tasks on an existing Ray cluster.

The design (``docs/queue.md``): the *driver* (``capctl run --backend ray``) claims ready jobs in the
results database exactly as a local worker would, and submits each as a Ray task with one CPU and
``max_retries`` (Ray re-executes a task whose node died). The task opens the same database URL,
heartbeats the job, runs it through the pipeline (which resumes from the last checkpoint when a
run of the same config was interrupted) and records done or failed. The database must therefore
be reachable from every node (PostgreSQL; SQLite only when every Ray worker runs on the machine
that holds the file), and the results directory must be storage every node reads and writes at
the same path (a shared filesystem mount).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from capctl.errors import UserError

__all__ = ["run_with_ray", "execute_job"]


def execute_job(db_url: str, results_dir: str, experiments: str, job_id: int, heartbeat_s: float = 10.0
                ) -> dict[str, Any]:
    """One job, inside a Ray task (or anywhere): run it and record the outcome in the database."""
    import torch

    from capctl import queue
    from capctl.config import load_matrix
    from capctl.store import repo
    from capctl.store.db import Store

    torch.set_num_threads(1)
    store = Store(db_url, results_dir=results_dir)
    try:
        # the task's own process holds the job from here (a retry takes it over from a dead one)
        job = queue.adopt(store, job_id, repo.process_name())
        if job is None:
            return {"job": job_id, "status": "handed-back", "detail": "no longer running: handed back meanwhile"}
        status, detail = queue.execute(store, load_matrix(experiments), job, heartbeat_s)
        return {"job": job_id, "status": status, "detail": detail}
    finally:
        store.dispose()


def run_with_ray(store, experiments: Path, *, address: str | None = None, max_parallel: int | None = None,
                 max_retries: int = 2, stale_after_s: float = 120.0, poll_s: float = 0.5,
                 on_event=None) -> int:
    """Drain the queue through Ray; the number of jobs done."""
    try:
        import ray
    except ImportError:
        raise UserError("the Ray backend needs ray: pip install -e '.[ray]'") from None
    from capctl import queue
    from capctl.store import repo
    from capctl.store.db import is_memory_url

    queue.check_timing(stale_after_s)
    url = store.engine.url.render_as_string(hide_password=False)
    if is_memory_url(url):
        raise UserError("an in-memory database (sqlite://) is private to one process: Ray tasks cannot share it; "
                        "use a SQLite file or PostgreSQL")
    results = str(store.results_dir.resolve())
    if url.startswith("sqlite:///") and not url.startswith("sqlite:////"):
        url = "sqlite:///" + str(Path(url[len("sqlite:///"):]).resolve())
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    task = ray.remote(num_cpus=1, max_retries=max_retries)(execute_job)
    capacity = max_parallel or max(1, int(ray.cluster_resources().get("CPU", 1)))
    pending: dict[Any, int] = {}
    deferred: dict[int, float] = {}  # job id: the time.monotonic() before which the driver leaves it
    done = 0
    try:
        while True:
            now = time.monotonic()
            for jid in [jid for jid, until in deferred.items() if until <= now]:
                del deferred[jid]
            while len(pending) < capacity:
                # the driver's claim (not a host:pid: its own liveness says nothing about the task's)
                job = queue.claim(store, f"ray-driver/{repo.this_host()}/{os.getpid()}", stale_after_s,
                                  exclude=deferred)
                if job is None:
                    break
                pending[task.remote(url, results, str(experiments), job.id)] = job.id
                if on_event:
                    on_event("start", job, "")
            if not pending:
                if queue.drained(store):
                    return done
                time.sleep(poll_s)
                continue
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
            for ref in ready:
                jid = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except Exception as exc:  # the task itself died (out of retries): record it
                    out = {"job": jid, "status": queue.fail(store, jid, f"Ray task failed: {exc}")}
                done += out["status"] == "done"
                if out["status"] == "deferred":  # its config trains elsewhere: left for a while, as a worker does
                    deferred[jid] = time.monotonic() + queue.DEFER_S
                if out["status"] == "handed-back":
                    continue
                if on_event:
                    on_event(out["status"], jid, out.get("detail", ""))
    finally:
        if started_here:
            ray.shutdown()
