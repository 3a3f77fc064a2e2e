"""``capctl evaluate``: metrics from the six initial states over T, stored, tabled and plotted."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from capctl.cli._common import check_horizon, evaluate_and_show
from capctl.cli.app import app, console, matrix, progress_bar, store
from capctl.errors import UserError

CONTROLLERS = ("pd",)


@app.command("evaluate")
def evaluate_cmd(
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="experiment id (e.g. 1, or 11:1e-3)")] = None,
    controller: Annotated[str | None, typer.Option("--controller", "-c", help="baseline controller: pd")] = None,
    run: Annotated[int | None, typer.Option("--run", "-r", help="id of a finished expert or learner run")] = None,
    horizon: Annotated[float | None, typer.Option("--horizon", help="override T (s)")] = None,
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="profile (may shorten T)")] = None,
    force: Annotated[bool, typer.Option("--force", help="evaluate again even if stored")] = False,
    plot: Annotated[bool, typer.Option("--plot/--no-plot", help="write the alpha(t) figure "
                                                              "(<results>/figures/<exp>_<what>_trace.png, .pdf)")
                    ] = True,
    checkpoints: Annotated[bool, typer.Option("--checkpoints", help="with --run: evaluate every checkpoint over "
                                                                    "--horizon (default 300 s) into the run's curve")
                           ] = False,
    step: Annotated[int | None, typer.Option("--step", help="with --run: evaluate the run's weights at this step "
                                             "(a checkpoint, or its last step for the final weights) instead "
                                             "of the model it hands on")] = None,
) -> None:
    """Evaluate a trained policy (deterministic) or a baseline controller from the six initial states."""
    if checkpoints:
        if step is not None:
            raise UserError("give either --checkpoints (every step) or --step N (one), not both")
        _checkpoints(run, horizon)
        return
    if step is not None and run is None:
        raise UserError("--step needs --run ID: it picks one of that run's checkpoints")
    if run is None and controller is None:
        controller = "pd"
    if controller is not None and controller not in CONTROLLERS:
        raise UserError(f"unknown controller {controller!r}; known: {', '.join(CONTROLLERS)}")
    if run is not None and controller is not None:
        raise UserError("give either --run or --controller, not both")
    if run is None and exp is None:
        exp = "1"
    check_horizon(horizon)
    m = matrix()
    if exp is not None:
        m.experiment(exp)  # validate before anything is written
    if profile is not None:
        m.profile(profile)
    st = store()
    from capctl.store import repo

    if run is not None:
        src = repo.get_run(st, run)  # a clear error before the progress bar
        if step is not None and src.config.get("method") == "bc":
            raise UserError(f"run {run} is a BC learner: it has one policy and no checkpoints; evaluate it "
                            "without --step")
    evaluate_and_show(st, m, exp=exp, controller=controller, run=run, profile=profile, horizon=horizon,
                      force=force, step=step, plot=plot)


def _checkpoints(run: int | None, horizon: float | None) -> None:
    """``evaluate --run ID --checkpoints``: every checkpoint of an expert over ``--horizon`` into its curve."""
    if run is None:
        raise UserError("--checkpoints needs --run ID (an expert run)")
    check_horizon(horizon)
    h = 300.0 if horizon is None else horizon
    m = matrix()
    st = store()
    from capctl import pipeline
    from capctl.store import repo

    repo.get_run(st, run)
    bar, update = progress_bar(f"evaluating checkpoints of run {run}")
    with bar:
        rows = pipeline.checkpoint_curve(st, m, run_id=run, horizon_s=h, progress=update)
    t = Table(title=f"run {run}: checkpoints over {h:g} s from the six states (deterministic)")
    for col in ("step", "duty_cycle", "rms_deg", "max_deg", "min_deg"):
        t.add_column(col, justify="right")
    for step in sorted(rows):
        r = rows[step]
        t.add_row(f"{step:,}", *(f"{r.get(c, float('nan')):.3f}"
                                 for c in ("duty_cycle", "rms_deg", "max_deg", "min_deg")))
    console.print(t)
