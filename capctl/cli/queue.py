"""``capctl queue``, ``capctl run``, ``capctl status``: the matrix as dependent jobs, run by workers."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from typing import Annotated

import typer
from rich.live import Live
from rich.table import Table

from capctl.cli.app import app, console, err_console, fail, int_list, matrix, state, store
from capctl.errors import CapctlError, UserError


def _list(text: str | None, default: tuple[str, ...] = ()) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()] if text else list(default)


def _queue(m, st, exp: str, stages: str | None, ablations: str | None, seeds: str, profile: str,
           max_attempts: int):
    from capctl import queue

    keys = queue.parse_experiments(m, exp)
    return queue.expand(st, m, experiments=keys, stages=_list(stages, queue.STAGES),
                        ablations=_list(ablations), seeds=int_list(seeds, "--seeds"), profile=profile,
                        max_attempts=max_attempts)


@app.command("queue")
def queue_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiments: all, 1-14, or 1,3,11:1e-2")] = "all",
    stages: Annotated[str | None, typer.Option("--stages", help="expert,rollout,imitate,evaluate (default all)")
                      ] = None,
    ablations: Annotated[str | None, typer.Option("--ablations", help="algo,reward,learner,expert-buffer")] = None,
    seeds: Annotated[str, typer.Option("--seeds", help="seeds, e.g. 0,1,2")] = "0",
    profile: Annotated[str, typer.Option("--profile", "-p")] = "quick",
    max_attempts: Annotated[int, typer.Option("--max-attempts", help="tries per job before it fails")] = 3,
) -> None:
    """Expand the matrix into jobs with their dependencies (queuing twice adds nothing)."""
    try:
        m = matrix()
        m.profile(profile)
        if max_attempts < 1:
            raise UserError("--max-attempts must be >= 1")
        st = store()
        out = _queue(m, st, exp, stages, ablations, seeds, profile, max_attempts)
    except CapctlError as exc:
        fail(exc)
    console.print(f"{out.created} new job(s) queued, {len(set(out.jobs)) - out.created} already there; "
                  "run them with: capctl run")


@app.command("worker", hidden=True)
def worker_cmd(name: Annotated[str, typer.Option("--name")] = "",
               stale_after: Annotated[float, typer.Option("--stale-after")] = 120.0,
               lockstep: Annotated[int, typer.Option("--lockstep")] = 1) -> None:
    """One worker process (what ``capctl run --workers N`` starts N of)."""
    try:
        from capctl import queue

        m, st = matrix(), store()
        n = queue.work(st, m, worker=name or None, stale_after_s=stale_after, lockstep=lockstep,
                       on_event=lambda ev, job, msg: err_console.print(f"{name}: {ev} job {job.id} {job.label} {msg}",
                                                                      highlight=False, markup=False))
    except CapctlError as exc:
        fail(exc)
    err_console.print(f"{name}: idle, {n} job(s) done", markup=False)


@app.command("run")
def run_cmd(
    workers: Annotated[int, typer.Option("--workers", "-w", help="parallel local workers (default: cores)")] = 0,
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="queue this experiment's pipeline first")] = None,
    profile: Annotated[str, typer.Option("--profile", "-p", help="profile for --exp")] = "quick",
    seeds: Annotated[str, typer.Option("--seeds")] = "0",
    stale_after: Annotated[float, typer.Option("--stale-after", help="s without heartbeat before a job is "
                                                                      "handed back")] = 120.0,
    table: Annotated[bool, typer.Option("--table/--no-table", help="print the experiment's paper table after")
                     ] = True,
    backend: Annotated[str, typer.Option("--backend", help="local (worker processes) | ray")] = "local",
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (default: "
                                                                   "RAY_ADDRESS or a local Ray)")] = None,
    lockstep: Annotated[int, typer.Option("--lockstep", help="local workers: train up to N ready SAC expert "
                                                             "(or GAIL-SAC learner) jobs together in one process "
                                                             "(docs/lockstep.md)")] = 1,
) -> None:
    """Run ready jobs until none is left; with --exp, queue that experiment's whole pipeline first."""
    try:
        m = matrix()
        if exp is not None:
            m.experiment(exp)
            m.profile(profile)
        st = store()
        if exp is not None:
            out = _queue(m, st, exp, None, None, seeds, profile, 3)
            console.print(f"queued {out.created} new job(s) for experiment {exp} ({profile})")
        if backend not in ("local", "ray"):
            raise UserError(f"unknown backend {backend!r}; known: local, ray")
        if lockstep < 1:
            raise UserError("--lockstep must be >= 1")
        if lockstep > 1 and backend == "ray":
            raise UserError("--lockstep is for local workers; Ray tasks train one run each")
        if backend == "ray":
            from capctl.config import default_matrix_path
            from capctl.ray_backend import run_with_ray

            n = run_with_ray(st, (state.experiments or default_matrix_path()).resolve(), address=address,
                             max_parallel=workers or None, stale_after_s=stale_after,
                             on_event=lambda ev, job, msg: err_console.print(
                                 f"ray: {ev} job {getattr(job, 'id', job)} {msg}", markup=False, highlight=False))
            console.print(f"ray: {n} job(s) done")
        else:
            n = workers or os.cpu_count() or 1
            _drain(st, n, stale_after, lockstep)
    except CapctlError as exc:
        fail(exc)
    _print_status(st)
    if exp is not None and table:
        _paper_table_for(m, st, exp, profile)


def _drain(st, n: int, stale_after: float, lockstep: int = 1) -> None:
    from capctl import queue

    base = [sys.executable, "-m", "capctl"]
    if state.experiments is not None:
        base += ["--experiments", str(state.experiments)]
    base += ["--results", str(state.results)]
    if state.db:
        base += ["--db", state.db]
    procs = [subprocess.Popen([*base, "worker", "--name", f"w{i}", "--stale-after", str(stale_after),
                               "--lockstep", str(lockstep)])
             for i in range(n)]
    try:
        with Live(_status_table(queue.status_counts(st)), console=console, refresh_per_second=2,
                  transient=True) as live:
            while any(p.poll() is None for p in procs):
                live.update(_status_table(queue.status_counts(st)))
                time.sleep(0.5)
    except KeyboardInterrupt:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait()
        raise


def _status_table(counts) -> Table:
    t = Table(title="queue")
    for col in ("stage", "queued", "running", "done", "failed"):
        t.add_column(col, justify="right" if col != "stage" else "left")
    for stage, c in counts.items():
        t.add_row(stage, *(str(c.get(k, 0)) for k in ("queued", "running", "done", "failed")))
    return t


def _print_status(st) -> None:
    from capctl import queue

    console.print(_status_table(queue.status_counts(st)))
    blocked = queue.blocked(st)
    failed = [j for j in queue.jobs(st) if j.status == "failed"]
    for j in failed:
        console.print(f"[red]failed[/] job {j.id} ({j.label}) after {j.attempts} attempt(s): {j.error}",
                      highlight=False)
    for jid, why in sorted(blocked.items()):
        console.print(f"[yellow]waiting[/] job {jid}: {why}", highlight=False)


def _paper_table_for(m, st, exp: str, profile: str) -> None:
    """The paper's table that holds this experiment, with the published values beside."""
    from capctl.cli.report import report_cmd
    from capctl.report import tables

    n = next((k for k, exps in tables.PAPER_TABLES.items() if m.experiment(exp).key in exps), None)
    if n is None:
        return
    try:
        report_cmd(table=n, paper=True, fmt="rich", out=None, profile=profile, baseline=False, ablation=None,
                   all_=False, exp=None)
    except typer.Exit as e:
        if e.exit_code not in (0, 1, None):  # 1: nothing to print yet, already said why
            raise


@app.command("status")
def status_cmd(watch: Annotated[bool, typer.Option("--watch", help="live view until Ctrl-C")] = False) -> None:
    """The queue per stage (queued, running, done, failed), failures and waiting jobs."""
    try:
        from capctl import queue

        st = store()
        if watch:
            with Live(_status_table(queue.status_counts(st)), console=console, refresh_per_second=1) as live:
                try:
                    while True:
                        time.sleep(1)
                        live.update(_status_table(queue.status_counts(st)))
                except KeyboardInterrupt:
                    pass
    except CapctlError as exc:
        fail(exc)
    _print_status(st)
