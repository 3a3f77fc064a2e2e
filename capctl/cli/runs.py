"""``capctl runs`` and ``capctl runs show ID``: what ran, with status, config, artifacts, metrics."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.table import Table

from capctl.cli.app import app, console, fail, store
from capctl.errors import CapctlError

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
    try:
        from capctl.store import repo

        st = store()
        repo.mark_stale_runs(st)
        runs = repo.list_runs(st, kind=kind, experiment_key=exp)
    except CapctlError as exc:
        fail(exc)
    t = Table(title=f"Runs ({st.url})")
    for col in ("id", "kind", "exp", "name", "status", "steps", "started", "ended"):
        t.add_column(col)
    for r in runs:
        steps = f"{r.timesteps_done:,}" + (f"/{r.total_timesteps:,}" if r.total_timesteps else "")
        t.add_row(str(r.id), r.kind, r.experiment.key, r.name,
                  f"[{STATUS_STYLE.get(r.status, '')}]{r.status}[/]", steps,
                  r.started_at.strftime("%Y-%m-%d %H:%M:%S"),
                  r.ended_at.strftime("%Y-%m-%d %H:%M:%S") if r.ended_at else "")
    console.print(t)
    if not runs:
        console.print("no runs yet: try capctl train expert --exp 1 --profile smoke")


@runs_app.command("show")
def runs_show(run_id: Annotated[int, typer.Argument(help="run id")],
              config: Annotated[bool, typer.Option("--config/--no-config", help="print the resolved config")] = True
              ) -> None:
    """Everything recorded about one run."""
    try:
        from capctl.store import repo

        st = store()
        repo.mark_stale_runs(st)
        r = repo.get_run(st, run_id)
        metrics = repo.metric_summary(st, run_id)
    except CapctlError as exc:
        fail(exc)
    console.print(f"[bold]run {r.id}[/] {r.name}")
    for k in ("kind", "status", "algo", "reward", "profile", "seed", "total_timesteps", "timesteps_done",
              "config_hash", "git_commit", "host", "pid", "started_at", "ended_at", "heartbeat_at", "error",
              "parent_run_id"):
        v = getattr(r, k)
        if v is not None:
            console.print(f"  {k:16s} {v}", highlight=False)
    console.print(f"  {'experiment':16s} {r.experiment.key}: {r.experiment.description}", highlight=False)
    console.print(f"  {'versions':16s} " + ", ".join(f"{k} {v}" for k, v in r.versions.items()), highlight=False)
    if r.artifacts:
        t = Table(title="artifacts")
        for col in ("id", "kind", "step", "path", "size", "sha256"):
            t.add_column(col)
        for a in r.artifacts:
            t.add_row(str(a.id), a.kind, "" if a.step is None else f"{a.step:,}", a.path, f"{a.size:,}",
                      a.sha256[:16])
        console.print(t)
    if metrics:
        t = Table(title="metrics")
        for col in ("name", "points", "last"):
            t.add_column(col)
        for name, n, last in metrics:
            t.add_row(name, str(n), f"{last:.6g}")
        console.print(t)
    if r.evaluations:
        from capctl.cli.evaluate import print_rows
        from capctl.pipeline import _row_dict

        print_rows([_row_dict(e) for e in r.evaluations], "evaluation")
    if config:
        console.print_json(json.dumps(r.config))
