"""``capctl evaluate``: metrics from the six initial states over T, a table and a figure."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from capctl.cli.app import app, console, fail, matrix, state
from capctl.errors import CapctlError, UserError

CONTROLLERS = ("pd",)


@app.command("evaluate")
def evaluate_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiment id (e.g. 1, or 11:1e-3)")] = "1",
    controller: Annotated[str, typer.Option("--controller", "-c", help="baseline controller: pd")] = "pd",
    horizon: Annotated[float | None, typer.Option("--horizon", help="override T (s)")] = None,
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="profile (may shorten T)")] = None,
    plot: Annotated[bool, typer.Option("--plot/--no-plot", help="write the alpha(t) figure")] = True,
) -> None:
    """Evaluate a controller from the six fixed initial states over the experiment's T."""
    try:
        if controller not in CONTROLLERS:
            raise UserError(f"unknown controller {controller!r}; known: {', '.join(CONTROLLERS)}")
        if horizon is not None and horizon <= 0:
            raise UserError("--horizon must be > 0")
        m = matrix()
        spec = m.env_spec(exp, profile=profile, eval_horizon_s=horizon)
        e = m.experiment(exp)
        from capctl.evaluation.runner import evaluate_controller

        with Progress(TextColumn("[bold]evaluating[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("steps"), TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task(f"exp {e.key} / {controller}", total=None)

            def progress(k: int, n: int) -> None:
                bar.update(task, completed=k, total=n)

            res = evaluate_controller(spec, controller, progress=progress)
    except CapctlError as exc:
        fail(exc)
    _print_result(res, f"Experiment {e.key} ({e.description}), controller {controller}, T = {spec.eval_horizon_s:g} s")
    if plot:
        from capctl.report.figures import plot_trace

        stem = Path(state.results) / "figures" / f"{e.label}_{controller}_trace"
        paths = plot_trace(res.time_s, res.alpha_deg, stem,
                           title=f"Experiment {e.key}: {e.description} ({controller})")
        console.print(f"figure: {paths[0]}  ({paths[1].suffix[1:]} beside it)")


def _print_result(res, title: str) -> None:
    t = Table(title=title)
    t.add_column("initial state", justify="right")
    t.add_column("alpha(0) deg", justify="right")
    t.add_column("RMS deg", justify="right")
    t.add_column("duty cycle", justify="right")
    t.add_column("max deg", justify="right")
    t.add_column("min deg", justify="right")
    t.add_column("rate > limit at", justify="right")
    for i, row in enumerate(res.per_state):
        exceeded = res.rate_limit_exceeded_s[i]
        t.add_row(str(i + 1), f"{res.alpha_deg[i, 0]:.1f}", f"{row['rms_deg']:.4f}", f"{row['duty_cycle']:.4f}",
                  f"{row['max_deg']:.4f}", f"{row['min_deg']:.4f}", "-" if exceeded is None else f"{exceeded:.1f} s")
    mean = res.mean
    t.add_section()
    t.add_row("mean", f"{res.alpha_deg[:, 0].mean():.1f}", f"{mean['rms_deg']:.4f}", f"{mean['duty_cycle']:.4f}",
              f"{mean['max_deg']:.4f}", f"{mean['min_deg']:.4f}", "", style="bold")
    console.print(t)
    console.print(f"{res.n_steps:,} agent steps in {res.wall_s:.1f} s")
