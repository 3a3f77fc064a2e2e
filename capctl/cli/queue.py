"""``capctl queue``, ``capctl run``, ``capctl status``: the matrix as dependent jobs, run by workers."""

from __future__ import annotations

import os
import sys
import threading
import time
from datetime import timedelta
from typing import Annotated

import typer
from rich.live import Live
from rich.table import Table

from capctl.cli._common import check_positive, check_timing, show_frame, with_globals
from capctl.cli.app import app, console, db_url, err_console, finite, int_list, matrix, results_dir, state, store
from capctl.errors import UserError


def _list(text: str | None, default: tuple[str, ...] = ()) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()] if text else list(default)


def _queue(m, st, exp: str, stages: str | None, ablations: str | None, seeds: str, profile: str,
           max_attempts: int, trainer: str | None = None, learner_trainer: str | None = None,
           timesteps: int | None = None, variants_only: bool = False):
    from capctl import queue

    keys = queue.parse_experiments(m, exp)
    return queue.expand(st, m, experiments=keys, stages=_list(stages, queue.STAGES),
                        ablations=_list(ablations), seeds=int_list(seeds, "--seeds"), profile=profile,
                        max_attempts=max_attempts, trainer=trainer, learner_trainer=learner_trainer,
                        timesteps=timesteps, variants_only=variants_only)


_TRAINER_HELP = ("how SAC experts and GAIL-SAC learners train: lean, lockstep (what run --lockstep N groups), "
                 "sb3; part of each job (docs/queue.md). Default: lean for experts, lean-sb3adam for learners. "
                 "DDPG experts train alone: sb3 under sb3, else lean (SB3's DDPG bit for bit)")
_LEARNER_TRAINER_HELP = ("the GAIL-SAC learners' trainer, if not --trainer's: lean-sb3adam (the lean update with "
                         "SB3's Adam: SB3's learner bit for bit, docs/imitation.md; the default), lean, lockstep, "
                         "lockstep-sb3adam (SB3's Adam, stacked: what run --lockstep N groups), sb3")


@app.command("queue")
def queue_cmd(
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="experiments: all (the default), 1-14, or "
                                                                "1,3,11:1e-2; with --missing: the report's --exp")
                   ] = None,
    stages: Annotated[str | None, typer.Option("--stages", help="expert,rollout,imitate,evaluate (default all)")
                      ] = None,
    ablations: Annotated[str | None, typer.Option("--ablations", help="algo,reward,learner,expert-buffer")] = None,
    seeds: Annotated[str, typer.Option("--seeds", help="seeds, e.g. 0,1,2 (with --missing: of rows with no run)")
                     ] = "0",
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="default quick; with --missing, the "
                                                                        "report's default")] = None,
    max_attempts: Annotated[int, typer.Option("--max-attempts", help="tries per job before it fails")] = 3,
    trainer: Annotated[str | None, typer.Option("--trainer", help=_TRAINER_HELP)] = None,
    learner_trainer: Annotated[str | None, typer.Option("--learner-trainer", help=_LEARNER_TRAINER_HELP)] = None,
    missing: Annotated[bool, typer.Option("--missing", help="queue exactly the runs a report lacks (capctl report "
                                                            "... --missing lists them): the report of --table N, "
                                                            "--baseline or --ablation K, else of all of them")
                       ] = False,
    table: Annotated[int | None, typer.Option("--table", "-t", help="with --missing: the paper's table 2-6")] = None,
    baseline: Annotated[bool, typer.Option("--baseline", help="with --missing: the baseline report")] = False,
    ablation: Annotated[str | None, typer.Option("--ablation", help="with --missing: this ablation's report")
                        ] = None,
    timesteps: Annotated[int | None, typer.Option("--timesteps", help="the experts' budget instead of the "
                                                                      "profile's (runs of their own identity; "
                                                                      "learners keep the profile's)")] = None,
    variants_only: Annotated[bool, typer.Option("--variants-only", help="with --ablations: only the ablations' "
                                                                        "variant runs, not the matrix's own beside "
                                                                        "them (e.g. a smaller-buffer learner again)")
                             ] = False,
) -> None:
    """Expand the matrix into jobs with their dependencies (queuing twice adds nothing); with --missing,
    the jobs of the runs a report lacks."""
    check_positive("--timesteps", timesteps)
    m = matrix()
    if profile is not None:
        m.profile(profile)
    if max_attempts < 1:
        raise UserError("--max-attempts must be >= 1")
    if missing and timesteps is not None:
        raise UserError("--timesteps goes without --missing: a report's missing runs are the profile's")
    if missing and variants_only:
        raise UserError("--variants-only goes without --missing: a report's missing runs are its own")
    if variants_only and not ablations:
        raise UserError("--variants-only queues the ablations' variant runs: name them with --ablations")
    if missing:
        out, what = _queue_missing(m, exp, stages, ablations, seeds, profile, max_attempts, trainer, table,
                                   baseline, ablation, learner_trainer)
    else:
        if table is not None or baseline or ablation is not None:
            raise UserError("--table, --baseline and --ablation go with --missing (the report whose runs to "
                            "queue); --ablations adds ablations to the matrix's jobs")
        st = store()
        out = _queue(m, st, exp or "all", stages, ablations, seeds, profile or "quick", max_attempts, trainer,
                     learner_trainer, timesteps, variants_only)
        what = ""
    if missing and not out.jobs:
        console.print(f"{what}nothing to queue", highlight=False)
        return
    done = f" ({out.created_done} of them done: their runs are stored)" if out.created_done else ""
    found = f" ({out.found_done} of them queued, now done: their runs were stored since)" if out.found_done else ""
    console.print(f"{what}{out.created} new job(s) queued{done}, {len(set(out.jobs)) - out.created} already "
                  f"there{found}; run them with: {with_globals('capctl run')}", highlight=False, soft_wrap=True)


@app.command("dequeue")
def dequeue_cmd(
    job: Annotated[str | None, typer.Option("--job", help="job ids, e.g. 23,29 (--dry-run with --exp or --stages "
                                                          "lists them)")] = None,
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="experiments: 1-14, or 1,3,11:1e-2")] = None,
    stages: Annotated[str | None, typer.Option("--stages", help="expert,rollout,imitate,evaluate")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="list what would be removed, remove nothing")] = False,
) -> None:
    """Take queued jobs off the queue: those matching every option given, with the queued jobs that
    depend on them. Running and finished jobs, runs and files stay; queuing again adds them back."""
    from capctl import queue

    if job is None and exp is None and stages is None:
        raise UserError("say which queued jobs to remove: --job, --exp and/or --stages (--dry-run lists them)")
    m = matrix()
    keys = queue.parse_experiments(m, exp) if exp is not None else None
    st = store()
    gone = queue.dequeue(st, m, job_ids=int_list(job, "--job") if job is not None else None, experiments=keys,
                         stages=_list(stages) if stages is not None else None, dry_run=dry_run)
    for j in gone:
        console.print(f"{'would remove' if dry_run else 'removed'} job {j.id} ({j.label})", highlight=False)
    if not gone:
        console.print("no queued job matches: nothing to remove", highlight=False)
    elif not dry_run:
        console.print(f"{len(gone)} job(s) removed; queuing them again adds them back "
                      f"({with_globals('capctl queue ...')})", highlight=False, soft_wrap=True)


def _queue_missing(m, exp, stages, ablations, seeds, profile, max_attempts, trainer, table, baseline, ablation,
                   learner_trainer=None):
    """``queue --missing``: the jobs of the runs the selected report lacks; (expansion, what it says first)."""
    from capctl import queue
    from capctl.report import tables

    if stages is not None or ablations is not None:
        raise UserError("--missing queues what the report lacks: leave --stages and --ablations out")
    if sum((table is not None, baseline, ablation is not None)) > 1:
        raise UserError("give at most one of --table N, --baseline, --ablation KIND with --missing")
    if exp is not None and table is not None:
        raise UserError("--exp goes with --baseline or --ablation; the paper's tables have their experiments")
    if table is not None:
        tables.check_table(table)
        if table == 1:
            raise UserError("Table 1 is the perturbation matrix: it needs no run (--table 2 to 6)")
    if ablation is not None and ablation not in tables.ABLATIONS:
        raise UserError(f"unknown ablation {ablation!r}; known: {', '.join(tables.ABLATIONS)}")
    exps = [m.experiment(k).key for k in queue.parse_experiments(m, exp)] if exp is not None else None
    seed_list = int_list(seeds, "--seeds")
    st = store()
    prof, lacking = tables.report_missing(st, m, table=table, baseline=baseline, ablation=ablation, exps=exps,
                                          profile=profile)
    out = queue.queue_missing(st, m, lacking, profile=prof, seeds=seed_list, max_attempts=max_attempts,
                              trainer=trainer, learner_trainer=learner_trainer)
    return out, f"{len(lacking)} run(s) missing (profile {prof}): "


def _refuse_memory_db() -> None:
    from capctl.store.db import is_memory_url

    if is_memory_url(db_url()):
        raise UserError("an in-memory database (sqlite://) is private to one process: workers cannot share it, "
                        "so nothing would run; use a SQLite file (the default) or PostgreSQL")


@app.command("worker", hidden=True)
def worker_cmd(name: Annotated[str, typer.Option("--name", help="ignored (older drivers pass it): a worker is "
                                                                "named host:pid")] = "",
               stale_after: Annotated[float, typer.Option("--stale-after", callback=finite("--stale-after"))] = 120.0,
               heartbeat: Annotated[float, typer.Option("--heartbeat", callback=finite("--heartbeat"))] = 10.0,
               lockstep: Annotated[int, typer.Option("--lockstep")] = 1,
               learner_lockstep: Annotated[int | None, typer.Option("--learner-lockstep")] = None) -> None:
    """One worker process (what ``capctl run --workers N`` starts N of), named host:pid."""
    from capctl import queue
    from capctl.store import repo

    me = repo.process_name()
    try:
        _refuse_memory_db()
        check_timing(stale_after, heartbeat)
        m, st = matrix(), store()
        n = queue.work(st, m, stale_after_s=stale_after, heartbeat_s=heartbeat, lockstep=lockstep,
                       learner_lockstep=learner_lockstep,
                       on_event=lambda ev, job, msg: err_console.print(f"{me}: {ev} job {job.id} {job.label} {msg}",
                                                                      highlight=False, markup=False))
    except KeyboardInterrupt:
        err_console.print(f"{me}: stopped; its job was handed back to the queue", markup=False)
        raise typer.Exit(code=130) from None
    err_console.print(f"{me}: idle, {n} job(s) done", markup=False)


@app.command("run")
def run_cmd(
    workers: Annotated[int, typer.Option("--workers", "-w", help="parallel local workers (default: cores)")] = 0,
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="queue this experiment's pipeline first")] = None,
    profile: Annotated[str, typer.Option("--profile", "-p", help="profile for --exp")] = "quick",
    seeds: Annotated[str, typer.Option("--seeds")] = "0",
    stale_after: Annotated[float, typer.Option("--stale-after", callback=finite("--stale-after"),
                                               help="s without heartbeat before a job is handed back (at least 3 "
                                                    "heartbeats)")] = 120.0,
    heartbeat: Annotated[float, typer.Option("--heartbeat", callback=finite("--heartbeat"),
                                             help="s between a running job's heartbeats")] = 10.0,
    table: Annotated[bool, typer.Option("--table/--no-table", help="print the experiment's paper table after")
                     ] = True,
    backend: Annotated[str, typer.Option("--backend", help="local (worker processes) | ray")] = "local",
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (default: "
                                                                   "RAY_ADDRESS or a local Ray)")] = None,
    lockstep: Annotated[int, typer.Option("--lockstep", help="local workers: train up to N ready SAC expert "
                                                             "(or GAIL-SAC learner) jobs queued with --trainer "
                                                             "lockstep together in one process (docs/lockstep.md)")
                        ] = 1,
    learner_lockstep: Annotated[int | None, typer.Option(
        "--learner-lockstep", help="the N of --lockstep for GAIL-SAC learner jobs alone (default: --lockstep's): "
                                   "experts three to a process and learners one, say (docs/lockstep.md)")] = None,
    trainer: Annotated[str | None, typer.Option("--trainer", help="for --exp: " + _TRAINER_HELP)] = None,
    learner_trainer: Annotated[str | None, typer.Option("--learner-trainer",
                                                        help="for --exp: " + _LEARNER_TRAINER_HELP)] = None,
) -> None:
    """Run ready jobs until none is left; with --exp, queue that experiment's whole pipeline first.

    Exits 1 when a job failed or was left unfinished (queued, blocked or still running), 0 when every
    job of the queue is done."""
    m = matrix()
    if exp is not None:
        m.experiment(exp)
        m.profile(profile)
    if backend not in ("local", "ray"):
        raise UserError(f"unknown backend {backend!r}; known: local, ray")
    if workers < 0:
        raise UserError(f"--workers must be >= 0 (0: one per core), got {workers}")
    for opt, n_ in (("--lockstep", lockstep), ("--learner-lockstep", learner_lockstep)):
        if n_ is not None and n_ < 1:
            raise UserError(f"{opt} must be >= 1, got {n_}")
    for opt, given in (("--trainer", trainer), ("--learner-trainer", learner_trainer)):
        if given is not None and exp is None:
            raise UserError(f"{opt} goes with --exp: it is part of the jobs it queues (queued jobs keep theirs)")
    if (lockstep > 1 or learner_lockstep is not None) and backend == "ray":
        raise UserError("--lockstep and --learner-lockstep are for local workers; Ray tasks train one run each")
    check_timing(stale_after, heartbeat)
    _refuse_memory_db()
    st = store()
    if exp is not None:
        out = _queue(m, st, exp, None, None, seeds, profile, 3, trainer, learner_trainer)
        console.print(f"queued {out.created} new job(s) for experiment {exp} ({profile})")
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
        try:
            _drain(st, n, stale_after, lockstep, heartbeat, learner_lockstep)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the workers have handed their jobs back
            err_console.print(f"stopped: every worker handed its job back to the queue "
                              f"({with_globals('capctl run')} again continues it)", highlight=False)
            raise typer.Exit(code=130) from None
    _print_status(st, stale_after)
    if exp is not None and table:
        _paper_table_for(m, st, exp, profile)
    unfinished = _unfinished(st)
    if unfinished:
        err_console.print(f"[bold red]Error:[/] {unfinished}", highlight=False, soft_wrap=True)
        raise typer.Exit(code=1)


def _unfinished(st) -> str | None:
    """Why the queue is not done (failed or unfinished jobs), or None when every job is done."""
    from capctl import queue

    counts: dict[str, int] = {}
    for c in queue.status_counts(st).values():
        for k, v in c.items():
            counts[k] = counts.get(k, 0) + v
    parts = [f"{counts[k]} job(s) {what}" for k, what in (("failed", "failed"), ("queued", "left queued"),
                                                          ("running", "still running")) if counts.get(k)]
    if not parts:
        return None
    return ", ".join(parts) + (f" ({with_globals('capctl status')} says which and why; "
                               f"{with_globals('capctl run')} again continues the queue)")


def _drain(st, n: int, stale_after: float, lockstep: int = 1, heartbeat: float = 10.0,
           learner_lockstep: int | None = None) -> None:
    """Run ``n`` local worker processes (:mod:`capctl.queue.pool`) under a live status table until every
    one has exited; then say which died and hand back their jobs."""
    from capctl import queue

    base = [sys.executable, "-m", "capctl"]
    if state.experiments is not None:
        base += ["--experiments", str(state.experiments)]
    base += ["--results", str(results_dir())]
    if state.db:
        base += ["--db", state.db]
    live = console.is_terminal  # a terminal: one live display; else the workers' lines only, as today
    procs = queue.start_workers([*base, "worker", "--stale-after", str(stale_after), "--heartbeat", str(heartbeat),
                                 "--lockstep", str(lockstep),
                                 *(["--learner-lockstep", str(learner_lockstep)] if learner_lockstep else [])],
                                n, capture_stderr=live)
    # under the live display the workers' lines go through its console, so they scroll above it
    pumps = [threading.Thread(target=_pump, args=(p.stderr,), daemon=True) for p in procs if p.stderr is not None]
    for t in pumps:
        t.start()
    try:
        if live:
            meter, started = queue.ProgressMeter(), time.monotonic()
            with Live(run_display(meter.sample(st)), console=console, refresh_per_second=2, transient=True) as lv:
                queue.wait_workers(procs, on_tick=lambda: lv.update(run_display(meter.sample(st),
                                                                                time.monotonic() - started)))
        else:
            queue.wait_workers(procs)
    finally:
        for t in pumps:  # every line a worker wrote is printed
            t.join(timeout=5)
    died, handed = queue.reap_workers(st, procs, stale_after)
    for why in died:
        err_console.print(why, highlight=False)
    for jid in handed:
        err_console.print(f"job {jid} of a dead worker handed back to the queue", highlight=False)


def _pump(stream) -> None:
    for line in stream:
        console.print(line.rstrip("\n"), markup=False, highlight=False, soft_wrap=True)


def _clock(s: float | None) -> str:
    if s is None:
        return "-"
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def run_display(progress, elapsed_s: float | None = None):
    """``capctl run``'s live display of a :class:`capctl.queue.QueueProgress`: one line of jobs done /
    total, then each running job's worker, label, steps, steps/s and ETA (80 columns: the label wraps,
    the numbers stay whole)."""
    from rich import box
    from rich.console import Group
    from rich.text import Text

    c = progress.counts
    head = f"jobs {c.get('done', 0)}/{progress.total} done, {c.get('running', 0)} running, " \
           f"{c.get('queued', 0)} queued, {c.get('failed', 0)} failed"
    if elapsed_s is not None:
        head += f"  ({_clock(elapsed_s)} elapsed)"
    t = Table(box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    for col in ("worker", "job", "steps", "steps/s", "ETA"):
        t.add_column(col, no_wrap=col != "job", overflow="fold",
                     justify="left" if col in ("worker", "job") else "right")
    for j in progress.running:
        steps = "-" if j.steps is None else f"{j.steps:,}" + (f"/{j.total:,}" if j.total else "")
        t.add_row(j.worker or "-", j.label, steps, "-" if j.steps_per_s is None else f"{j.steps_per_s:,.0f}",
                  _clock(j.eta_s))
    return Group(Text(head, style="bold"), t) if progress.running else Text(head, style="bold")


def _status_table(counts) -> Table:
    t = Table(title="queue")
    for col in ("stage", "queued", "running", "done", "failed"):
        t.add_column(col, justify="right" if col != "stage" else "left")
    for stage, c in counts.items():
        t.add_row(stage, *(str(c.get(k, 0)) for k in ("queued", "running", "done", "failed")))
    return t


def _run_progress(p, now) -> str:
    """``; run R: S/T steps, X steps/s, done in H:MM:SS (at HH:MM UTC)``, as far as it is known."""
    if p is None or p.run_id is None:
        return ""
    out = f"; run {p.run_id}: {p.steps or 0:,}" + (f"/{p.total:,}" if p.total else "") + " steps"
    if p.steps_per_s:
        out += f", {p.steps_per_s:,.0f} steps/s"
    if p.eta_s is not None:
        out += f", done in {_clock(p.eta_s)} (at {(now + timedelta(seconds=p.eta_s)):%H:%M} UTC)"
    return out


def _print_status(st, stale_after: float = 120.0) -> None:
    from capctl import queue
    from capctl.store.db import utcnow

    console.print(_status_table(queue.status_counts(st)))
    blocked = queue.blocked(st)
    dead = {j.id: why for j, why in queue.dead_jobs(st, stale_after)}
    progress = {p.job_id: p for p in queue.ProgressMeter().sample(st).running}
    now = utcnow()
    every = queue.jobs(st)  # read once: the running, failed and next jobs below are all of it
    for j in every:
        if j.status != "running":
            continue
        age = (now - j.heartbeat_at).total_seconds() if j.heartbeat_at else float("inf")
        if j.id in dead:
            console.print(f"[red]dead[/] job {j.id} ({j.label}): {dead[j.id]}; handed back to the queue by the "
                          f"next worker that looks ({with_globals('capctl run')}); "
                          f"{queue.attempt_note(j, queue.progress_of(st, j))}", highlight=False)
        else:
            console.print(f"[yellow]running[/] job {j.id} ({j.label}) in worker {j.worker}, attempt {j.attempts}: "
                          f"heartbeat {age:.0f} s ago; handed back if it stays silent for {stale_after - age:.0f} s "
                          f"more{_run_progress(progress.get(j.id), now)}", highlight=False)
    failed = [j for j in every if j.status == "failed"]
    for j in failed:
        console.print(f"[red]failed[/] job {j.id} ({j.label}) after {j.attempts} attempt(s): {j.error}",
                      highlight=False)
    for jid, why in sorted(blocked.items()):
        console.print(f"[yellow]waiting[/] job {jid}: {why}", highlight=False)
    by_id = {j.id: j for j in every}
    ready = queue.next_ready(st, limit=4)
    later = sum(1 for j in by_id.values() if j.status == "queued") - len(blocked)
    if ready:  # what a free worker takes, in its order (a lockstep worker takes a group's peers with the first)
        console.print("next: " + ", then ".join(f"job {i} ({by_id[i].label})" for i in ready)
                      + (f"; {later - len(ready)} more queued" if later > len(ready) else ""), highlight=False)
    elif later:
        console.print(f"next: none ready; {later} queued job(s) wait for the running ones", highlight=False)
    _print_work_left(every, list(progress.values()), blocked)


def _print_work_left(every, running, blocked) -> None:
    """``training left: ...``: the steps the queue's expert and learner jobs have left and, at the rate
    the running jobs train now, how long that takes (nothing where no training is left, or where the
    experiments file does not load: the rest of the status does not need it)."""
    from capctl import queue
    from capctl.errors import CapctlError

    try:
        m = matrix()
    except CapctlError:
        return
    left = queue.work_left(m, every, running, blocked)
    parts = [f"{left.steps[stage]:,} {what} steps ({left.jobs.get(stage, 0)} job(s))"
             for stage, what in (("expert", "expert"), ("imitate", "learner")) if left.jobs.get(stage)]
    if not parts:
        return
    out = "training left: " + ", ".join(parts)
    if left.eta_s is not None:
        out += (f"; at the rate the {left.measured} running job(s) train now, {left.rate:,.0f} steps/s together, "
                f"about {left.eta_s / 3600:,.1f} h")
    out += " (a queued job counts its whole budget; rollouts and evaluations take minutes each)"
    if left.unknown:
        out += f"; job(s) {', '.join(map(str, left.unknown))} not counted: the matrix no longer resolves their budget"
    console.print(out, highlight=False)


def _paper_table_for(m, st, exp: str, profile: str) -> None:
    """The paper's table that holds this experiment, with the published values beside (as ``capctl
    report --table N --paper`` shows it; none yet: said, with what is missing)."""
    from capctl.report import tables

    n = next((k for k, exps in tables.PAPER_TABLES.items() if m.experiment(exp).key in exps), None)
    if n is None:
        return
    show_frame(tables.paper_table(st, m, n, profile=profile, paper=True), selectors={"--table": str(n)})


@app.command("status")
def status_cmd(watch: Annotated[bool, typer.Option("--watch", help="live view until Ctrl-C")] = False,
               stale_after: Annotated[float, typer.Option("--stale-after", callback=finite("--stale-after", 0),
                                                          help="the workers' --stale-after (when a silent job is "
                                                               "handed back)")] = 120.0) -> None:
    """The queue per stage (queued, running, done, failed), running jobs and whether their workers
    live (and when a silent one's job is handed back), failures and waiting jobs."""
    from capctl import queue

    st = store(create=False)
    if watch:
        with Live(_status_table(queue.status_counts(st)), console=console, refresh_per_second=1) as live:
            try:
                while True:
                    time.sleep(1)
                    live.update(_status_table(queue.status_counts(st)))
            except KeyboardInterrupt:
                pass
    _print_status(st, stale_after)
