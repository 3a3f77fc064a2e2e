"""``capctl runs``, ``capctl runs show ID`` (what ran, with status, config, artifacts, metrics) and
``capctl runs resume ID`` (an interrupted expert or learner, by its id)."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Annotated

import typer
from rich.table import Table

from capctl.cli._common import print_rows, with_globals
from capctl.cli.app import app, console, store

runs_app = typer.Typer(help="List and inspect recorded runs.", invoke_without_command=True)
app.add_typer(runs_app, name="runs")

STATUS_STYLE = {"finished": "green", "running": "yellow", "failed": "red", "interrupted": "magenta", "stale": "red"}


@runs_app.callback()
def runs_list(
    ctx: typer.Context,
    kind: Annotated[str | None, typer.Option("--kind", help="expert | rollout | learner | evaluation")] = None,
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="only this experiment")] = None,
) -> None:
    """List recorded runs."""
    if ctx.invoked_subcommand is not None:
        return
    from capctl.store import repo

    st = store(create=False)
    repo.mark_stale_runs(st)
    runs = repo.list_runs(st, kind=kind, experiment_key=exp)
    t = runs_table(runs, title=f"Runs ({st.url})")
    if console.is_terminal:
        console.print(t)
    else:  # piped: one line per run, never wrapped, whatever the width (grep and awk keep working)
        console.print(t, width=max(console.width, _natural_width(t)), crop=False, soft_wrap=True)
    if not runs:
        console.print(f"no runs yet: try {with_globals('capctl train expert --exp 1 --profile smoke')}",
                      highlight=False, soft_wrap=True)


def _short_name(r) -> str:
    """The run's name less what other columns say (the experiment's ``expNN__`` prefix)."""
    label, _, rest = r.name.partition("__")
    return rest if rest and label.startswith("exp") else r.name


def _steps(r) -> str:
    """``600/600``, ``1.5M/4M``: whole numbers, never cut (exact abbreviations only)."""
    def n(v: int) -> str:
        for unit, div in (("M", 1_000_000), ("k", 1_000)):
            if v >= div and v % (div // 10) == 0:
                return f"{v / div:g}{unit}"
        return f"{v:,}"

    return n(r.timesteps_done or 0) + (f"/{n(r.total_timesteps)}" if r.total_timesteps else "")


def runs_table(runs, title: str) -> Table:
    """The run list: fits 80 columns (the name wraps at ``__``, every other cell is whole on one line)."""
    from rich import box

    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    for col in ("id", "kind", "exp", "name", "profile", "status", "steps", "started"):
        t.add_column(col, no_wrap=col != "name", overflow="fold" if col == "name" else "ellipsis",
                     justify="right" if col in ("id", "steps") else "left")
    for r in runs:
        t.add_row(str(r.id), r.kind, r.experiment.key, _short_name(r).replace("__", " "), r.profile or "-",
                  f"[{STATUS_STYLE.get(r.status, '')}]{r.status}[/]", _steps(r),
                  r.started_at.strftime("%m-%d %H:%M"))
    return t


def _natural_width(t: Table) -> int:
    from rich.console import Console

    return Console(width=10_000).measure(t).maximum


@runs_app.command("resume")
def runs_resume(run_id: Annotated[int, typer.Argument(help="run id of an interrupted, failed or stale expert or "
                                                           "learner")],
                evaluate: Annotated[bool, typer.Option("--evaluate/--no-evaluate", help="evaluate the model it hands "
                                                                                      "on over T afterwards")] = True
                ) -> None:
    """Resume an interrupted expert or learner from its newest valid checkpoint, as itself: the
    arguments it was started with are read from its recorded config (no --exp, --seed, --trainer to
    repeat), and it is refused where they make another config now."""
    from capctl import pipeline
    from capctl.cli._common import evaluate_and_show
    from capctl.cli.app import matrix, with_progress

    m, st = matrix(), store(create=False, writes=True)
    kind, args = pipeline.resume_args(st, m, run_id)  # refused before anything is written
    out = with_progress(f"resuming run {run_id} ({kind}, exp {args['exp']})",
                        lambda update: pipeline.resume_run(st, m, run_id, progress=update))
    console.print(f"run {out.run_id} finished: {out.timesteps:,} steps", highlight=False)
    if evaluate:
        evaluate_and_show(st, m, run=out.run_id, profile=args["profile"])


@runs_app.command("select")
def runs_select(runs: Annotated[str, typer.Argument(help="run ids of finished GAIL learners, comma-separated")],
                evaluate: Annotated[bool, typer.Option("--evaluate/--no-evaluate", help="evaluate the model it hands "
                                                                                      "on over T afterwards")] = True
                ) -> None:
    """Hand on a learner's best-validation weights without training it again: for a finished GAIL
    learner that hands on its final weights while its profile's learners select theirs
    (learner_selection), or that selected under another selection than its profile's now (validation
    states, rank), the learner that profile asks for, as a run of its own made from the source's
    checkpoints (docs/choices.md). Refused, nothing written, where they are gone."""
    from capctl import pipeline
    from capctl.cli._common import evaluate_and_show, selection_note
    from capctl.cli.app import int_list, matrix, with_progress
    from capctl.store import repo

    ids = int_list(runs, "RUNS")
    m, st = matrix(), store(create=False, writes=True)
    for run_id in ids:  # each refused, nothing written, before any is scored
        pipeline.check_selectable(st, m, run_id)
    for run_id in ids:
        out = with_progress(f"scoring run {run_id}'s weights from the validation states",
                            lambda update, r=run_id: pipeline.select_trained_learner(st, m, r, progress=update))
        if out.status == "already-finished":
            console.print(f"run {out.run_id} is already run {run_id} with its profile's selection; nothing to do",
                          highlight=False)
            continue
        console.print(f"run {out.run_id}: run {run_id}'s training, its weights selected.{selection_note(out.selected)}",
                      highlight=False, soft_wrap=True)
        if evaluate:
            evaluate_and_show(st, m, run=out.run_id, profile=repo.get_run(st, out.run_id).profile)


@runs_app.command("show")
def runs_show(run_id: Annotated[int, typer.Argument(help="run id")],
              config: Annotated[bool, typer.Option("--config/--no-config", help="print the resolved config")] = True
              ) -> None:
    """Everything recorded about one run."""
    from capctl.store import repo

    st = store(create=False)
    repo.mark_stale_runs(st)
    r = repo.get_run(st, run_id)
    metrics = repo.metric_summary(st, run_id)
    console.print(f"[bold]run {r.id}[/] {r.name}")
    for k in ("kind", "status", "algo", "reward", "profile", "seed", "total_timesteps", "timesteps_done",
              "config_hash", "git_commit", "host", "pid", "started_at", "ended_at", "heartbeat_at", "error",
              "parent_run_id"):
        v = getattr(r, k)
        if k == "profile" and v is None:  # always said: reports and hints select runs by it
            v = "- (none recorded: the matrix's own settings)"
        if v is not None:
            console.print(f"  {k:16s} {v}", highlight=False, soft_wrap=k != "error")
    console.print(f"  {'experiment':16s} {r.experiment.key}: {r.experiment.description}", highlight=False)
    console.print(f"  {'versions':16s} " + ", ".join(f"{k} {v}" for k, v in r.versions.items()), highlight=False)
    from capctl.store.queries import CLOCK_TRAIN, resumes

    trained = next((last for name, _, last in metrics if name == CLOCK_TRAIN), None)
    if trained is not None:
        console.print(f"  {'trained for':16s} {_clock_text(trained)} (its clock, over the steps kept)", highlight=False)
    if r.kind in ("expert", "learner") and (at := resumes(st, run_id)):
        console.print(f"  {'resumed from':16s} " + ", ".join(f"step {s:,}" for s in at), highlight=False)
    if r.artifacts:
        from rich import box

        t = Table(title="artifacts", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
        for col in ("id", "kind", "step", "size", "sha256", "path"):  # the path wraps; the numbers stay whole
            t.add_column(col, no_wrap=col != "path", overflow="fold", justify="right" if col in ("step", "size")
                         else "left")
        for a in r.artifacts:
            t.add_row(str(a.id), a.kind, "" if a.step is None else f"{a.step:,}", f"{a.size:,}", a.sha256[:12],
                      a.path)
        console.print(t)
    if metrics:
        from rich import box

        t = Table(title="metrics", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
        for col in ("name", "points", "last"):
            t.add_column(col, no_wrap=col != "name", overflow="fold", justify="left" if col == "name" else "right")
        for name, n, last in metrics:
            t.add_row(name, str(n), _last(name, last))
        console.print(t)
    if r.evaluations:
        from capctl.pipeline import _row_dict

        print_rows([_row_dict(e) for e in r.evaluations], "evaluation")
    if config:
        console.print_json(json.dumps(r.config))


def _clock_text(seconds: float) -> str:
    m, sec = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}"


def _last(name: str, value: float) -> str:
    """A curve's last value as the metrics table shows it: the training clock as a time."""
    from capctl.store.queries import CLOCK_TRAIN, CLOCK_UNIX

    if name == CLOCK_UNIX:
        return datetime.fromtimestamp(value, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    if name == CLOCK_TRAIN:
        return _clock_text(value)
    return f"{value:.6g}"
