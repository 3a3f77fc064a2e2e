"""``capctl evaluate``: metrics from the six initial states over T, stored, tabled and plotted."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from capctl.cli.app import app, console, fail, matrix, progress_bar, results_dir, store
from capctl.errors import CapctlError, UserError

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
            fail(UserError("give either --checkpoints (every step) or --step N (one), not both"))
        _checkpoints(run, horizon)
        return
    try:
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
        if horizon is not None and horizon <= 0:
            raise UserError("--horizon must be > 0")
        m = matrix()
        if exp is not None:
            m.experiment(exp)  # validate before anything is written
        if profile is not None:
            m.profile(profile)
        st = store()
        from capctl.store import repo

        if run is not None:
            repo.get_run(st, run)  # a clear error before the progress bar

        evaluate_and_show(st, m, exp=exp, controller=controller, run=run, profile=profile, horizon=horizon,
                          force=force, step=step, plot=plot)
    except CapctlError as exc:
        fail(exc)


def evaluate_and_show(st, m, *, exp: str | None = None, controller: str | None = None, run: int | None = None,
                      profile: str | None = None, horizon: float | None = None, force: bool = False,
                      step: int | None = None, plot: bool = True) -> None:
    """Evaluate (or find the stored evaluation), print its table and write its figure: what
    ``capctl evaluate`` shows, for every command that evaluates (``train expert``, ``imitate``)."""
    from capctl import pipeline
    from capctl.store import repo

    bar, update = progress_bar("evaluating")
    with bar:
        out = pipeline.evaluate(st, m, exp=exp, controller=controller, run_id=run, profile=profile,
                                horizon_s=horizon, force=force, progress=update, step=step, figure=plot)
    ev = repo.get_run(st, out.run_id)
    title = (f"Experiment {ev.experiment.key} ({ev.experiment.description}), "
             f"{'run ' + str(run) if run else controller}"
             f"{'' if step is None else f' at step {step:,}'}, T = {ev.config['horizon_s']:g} s")
    print_rows(out.per_state, title)
    if controller is not None:  # no training budget: it counts wherever its T is the profile's
        from capctl.report.tables import reports_at

        h = float(ev.config["horizon_s"])
        console.print(f"{controller.upper()} row at T = {h:g} s {reports_at(m, ev.experiment.key, h)}",
                      highlight=False, soft_wrap=True)
    if out.reused:
        console.print(f"[dim]stored evaluation run {out.run_id} (identical config); --force to evaluate again[/]")
    else:
        console.print(f"evaluation run {out.run_id}: {out.result.n_steps:,} agent steps in {out.result.wall_s:.1f} s")
        if force:  # a re-evaluation: say whether it reproduces the stored one (same identity)
            from capctl.store.bundle import compare_with_stored

            same = compare_with_stored(st, out.run_id)
            if same is not None:
                console.print(f"stored evaluation run {same[0]} of the same config: max |difference| per state "
                              f"{same[1]:.3g}" + (" (reproduced exactly)" if same[1] == 0 else ""),
                              highlight=False, soft_wrap=True)
    if plot and out.trace_path is not None:
        from capctl.report import plots

        stem = plots.trace_stem(results_dir() / "figures", m.experiment(ev.experiment.key).label, out.label)
        png = stem.with_name(stem.name + ".png")
        if out.reused or not png.exists():  # a new evaluation's figure is the pipeline's; a stored one's, drawn here
            png = plots.evaluation_figure(st, out.run_id, stem.parent).paths[0]
        console.print(f"figure: {png}  (pdf beside it)", highlight=False, soft_wrap=True)


def print_rows(rows, title: str) -> None:
    """The per-state metrics and their mean: whole numbers in 80 columns (short headers, the units and
    meanings in the caption), each row on one line."""
    import numpy as np
    from rich import box

    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
              caption="angles in deg; duty: fraction of T within 10 deg; rate limit: first time the body rate "
                      "exceeds its limit (s)", caption_justify="left")
    for col in ("state", "alpha(0)", "RMS", "duty", "max", "min", "rate limit"):
        t.add_column(col, justify="right", no_wrap=True)
    for r in rows:
        ex = r["rate_limit_exceeded_s"]
        t.add_row(str(r["state_index"] + 1), f"{r['initial_error_deg']:.1f}", f"{r['rms_deg']:.4f}",
                  f"{r['duty_cycle']:.4f}", f"{r['max_deg']:.4f}", f"{r['min_deg']:.4f}",
                  "-" if ex is None else f"{ex:.1f}")
    t.add_section()
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("initial_error_deg", "rms_deg", "duty_cycle",
                                                                "max_deg", "min_deg")}
    t.add_row("mean", f"{mean['initial_error_deg']:.1f}", f"{mean['rms_deg']:.4f}", f"{mean['duty_cycle']:.4f}",
              f"{mean['max_deg']:.4f}", f"{mean['min_deg']:.4f}", "", style="bold")
    console.print(t)


def _checkpoints(run: int | None, horizon: float | None) -> None:
    try:
        if run is None:
            raise UserError("--checkpoints needs --run ID (an expert run)")
        h = 300.0 if horizon is None else horizon
        m = matrix()
        st = store()
        from capctl import pipeline
        from capctl.store import repo

        repo.get_run(st, run)
        bar, update = progress_bar(f"evaluating checkpoints of run {run}")
        with bar:
            rows = pipeline.checkpoint_curve(st, m, run_id=run, horizon_s=h, progress=update)
    except CapctlError as exc:
        fail(exc)
    t = Table(title=f"run {run}: checkpoints over {h:g} s from the six states (deterministic)")
    for col in ("step", "duty_cycle", "rms_deg", "max_deg", "min_deg"):
        t.add_column(col, justify="right")
    for step in sorted(rows):
        r = rows[step]
        t.add_row(f"{step:,}", *(f"{r.get(c, float('nan')):.3f}"
                                 for c in ("duty_cycle", "rms_deg", "max_deg", "min_deg")))
    console.print(t)
