"""``capctl report`` and ``capctl plot``: the paper's tables and figures from the results database.

Options are parsed and checked here; the tables, figures and the ``--all`` directory are the
library's (:mod:`capctl.report`: ``tables``; ``traces``, ``groups``, ``curves``, ``run_curves``; ``site``),
which only reads the database (and the sha256-checked trace artifacts) and never imports torch or MuJoCo.
A row or panel whose runs are missing is not printed: the missing runs are listed with the commands that
make them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capctl.cli._common import print_missing, show_frame, write_report_dir
from capctl.cli.app import app, console, int_list, matrix, results_dir, store
from capctl.errors import UserError

plot_app = typer.Typer(help="Figures: alpha(t) traces, learning curves, the tables as bars.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")


def _exps(text: str | None) -> list[str] | None:
    if text is None:
        return None
    keys = [t.strip() for t in text.split(",") if t.strip()]
    if not keys:
        raise UserError("--exp needs at least one experiment id (e.g. 1 or 2,3,4)")
    return keys


@app.command("report")
def report_cmd(
    table: Annotated[int | None, typer.Option("--table", "-t", help="the paper's table: 1 (perturbation matrix) "
                                                                    "or 2-6 (learner vs expert)")] = None,
    paper: Annotated[bool, typer.Option("--paper", help="the published value and the difference beside each "
                                                        "measured one (tables 2-6)")] = False,
    fmt: Annotated[str, typer.Option("--format", "-F", help="rich | markdown | latex | csv")] = "rich",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="write to this file (with --all: directory)")
                   ] = None,
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="only runs of this profile (default: the "
                                                                        "profile of the run behind the newest "
                                                                        "finished evaluation in the database; "
                                                                        "quick when it has none)")] = None,
    baseline: Annotated[bool, typer.Option("--baseline", help="PD controller vs expert vs learner, "
                                                              "every experiment")] = False,
    ablation: Annotated[str | None, typer.Option("--ablation", help="algo | reward | learner | expert-buffer")
                        ] = None,
    all_: Annotated[bool, typer.Option("--all", help="every table (markdown and csv), every figure the database "
                                                     "supports and an index.md, under --out DIR")] = False,
    exp: Annotated[str | None, typer.Option("--exp", "-e", help="experiments for --baseline / --ablation "
                                                                "(e.g. 2,3,4; default: the paper's)")] = None,
    missing: Annotated[bool, typer.Option("--missing", help="list every missing run with the commands that make "
                                                            "it (default: one line that counts them)")] = False,
) -> None:
    """The paper's tables (and every figure, with --all) from the results database."""
    from capctl.report import tables

    chosen = [name for name, on in (("--table", table is not None), ("--baseline", baseline),
                                    ("--ablation", ablation is not None), ("--all", all_)) if on]
    if len(chosen) != 1:
        raise UserError("give one of --table N, --baseline, --ablation KIND or --all"
                        + (f" (not {' and '.join(chosen)})" if chosen else ""))
    if fmt not in tables.FORMATS:
        raise UserError(f"unknown format {fmt!r}; known: {', '.join(tables.FORMATS)}")
    if paper and (table is None or table == 1):
        raise UserError("--paper goes with --table 2 to 6 (the published learner and expert values)")
    if exp is not None and table is not None:
        raise UserError("--exp goes with --baseline or --ablation; the paper's tables have their experiments")
    if ablation is not None and ablation not in tables.ABLATIONS:
        raise UserError(f"unknown ablation {ablation!r}; known: {', '.join(tables.ABLATIONS)}")
    if table is not None:
        tables.check_table(table)
    m = matrix()
    if profile is not None:
        m.profile(profile)
    exps = _exps(exp)
    if exps:
        for k in exps:
            m.experiment(k)
    if table == 1:
        df = tables.table1(m)
    else:
        st = store(create=False)
        if all_:
            outdir = out if out is not None else results_dir() / "report"
            index = write_report_dir(st, m, outdir, profile)
            console.print(f"wrote {index} (tables under {outdir / 'tables'}, figures under "
                          f"{outdir / 'figures'})", highlight=False, soft_wrap=True)
            return
        if table is not None:
            df = tables.paper_table(st, m, table, profile=profile, paper=paper)
        elif baseline:
            df = tables.baseline_table(st, m, profile=profile, exps=exps)
        else:
            df = tables.ablation_table(st, m, ablation, profile=profile, exps=exps)
    if not show_frame(df, fmt, out, _selectors(table, baseline, ablation, exp), ablation, full=missing):
        raise typer.Exit(code=1)


def _selectors(table, baseline, ablation, exp) -> dict[str, str | None]:
    """This report's selecting options, as its command line has them (to print it again with --missing)."""
    out: dict[str, str | None] = {}
    if table is not None:
        out["--table"] = str(table)
    if baseline:
        out["--baseline"] = None
    if ablation is not None:
        out["--ablation"] = ablation
    if exp is not None:
        out["--exp"] = exp
    return out


# ------------------------------------------------------------------------------------ capctl plot
def _figure_out(out: Path | None) -> Path:
    return out if out is not None else results_dir() / "figures"


def _draw(build) -> None:
    """Make a figure with ``build()`` and say where it went; nothing to draw: the missing runs, exit 1."""
    from capctl.report import tables

    try:
        fig = build()
    except tables.NothingToReport as exc:  # not an error: what to run, listed, and exit 1
        console.print(str(exc), style="bold", highlight=False, markup=False, soft_wrap=True)
        print_missing(exc.missing)
        raise typer.Exit(code=1) from None
    _print_figure(fig)


def _print_figure(fig) -> None:
    console.print(f"figure: {fig.paths[0]}  ({', '.join(p.suffix[1:] for p in fig.paths[1:])} beside it)",
                  highlight=False, soft_wrap=True)
    if fig.missing:
        console.print("[dim]panels or lines not drawn:[/]")
        print_missing(fig.missing)


@plot_app.command("trace")
def plot_trace_cmd(
    run: Annotated[int | None, typer.Option("--run", "-r", help="an evaluation run, or an expert / learner run "
                                                                "(its newest evaluation)")] = None,
    exp_group: Annotated[str | None, typer.Option("--exp-group", "-g", help="single-failure | failure-misalignment "
                                                                            "| two-failures | gyro | gyro-drift")
                         ] = None,
    role: Annotated[str, typer.Option("--role", help="with --exp-group: expert | learner | pd")] = "expert",
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="with --exp-group: runs of this profile")
                       ] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="directory (default <results>/figures)")] = None,
) -> None:
    """alpha(t) from the six initial states: one evaluation, or one panel per experiment of a group."""
    from capctl.report import groups, traces

    def build():
        if (run is None) == (exp_group is None):
            raise UserError("give either --run ID or --exp-group NAME")
        if exp_group is not None and exp_group not in groups.GROUPS:
            raise UserError(f"unknown experiment group {exp_group!r}; known: {', '.join(groups.GROUPS)}")
        if role not in groups.ROLES:
            raise UserError(f"unknown role {role!r}; known: {', '.join(groups.ROLES)}")
        m = matrix()
        if profile is not None:
            m.profile(profile)
        st = store(create=False)
        if run is not None:
            return traces.trace_figure(st, m, run, _figure_out(out))
        else:
            return groups.group_figure(st, m, exp_group, role, profile, _figure_out(out))

    _draw(build)


@plot_app.command("bars")
def plot_bars_cmd(
    of: Annotated[str, typer.Option("--of", help="tables (the experiments of Tables 2-6: PD, expert, learner) | "
                                                 "algo | reward | learner | expert-buffer (an ablation)")] = "tables",
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="runs of this profile")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="directory (default <results>/figures)")] = None,
) -> None:
    """Duty cycle and RMS per experiment as bars: each seed a dot, the paper's value beside (Tables 2-6)."""
    from capctl.report import bars

    def build():
        if of not in bars.SETS:
            raise UserError(f"unknown --of {of!r}; known: {', '.join(bars.SETS)}")
        m = matrix()
        if profile is not None:
            m.profile(profile)
        return bars.bars_figure(store(create=False), m, of, profile, _figure_out(out))

    _draw(build)


@plot_app.command("curves")
def plot_curves_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiment id(s): 1, or 1,2,3 (one panel each)")],
    ablation: Annotated[str | None, typer.Option("--ablation", help="algo (SAC vs DDPG expert) | learner (GAIL-SAC "
                                                                    "vs GAIL-PPO) | expert-buffer")] = None,
    window: Annotated[int, typer.Option("--window", help="rolling mean over this many episodes")] = 20,
    profile: Annotated[str | None, typer.Option("--profile", "-p", help="runs of this profile")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="directory (default <results>/figures)")] = None,
    band: Annotated[bool, typer.Option("--band/--lines", help="several seeds of a series: their mean and a +-1 std "
                                                              "band (default: a line per seed)")] = False,
) -> None:
    """Mean episode reward over timesteps: learner (true reward) vs expert, or an ablation."""
    from capctl.report import curves

    def build():
        keys = _exps(exp)
        if ablation is not None and ablation not in curves.CURVE_ABLATIONS and ablation != "reward":
            raise UserError(f"unknown ablation {ablation!r}; known: algo, learner, expert-buffer")
        m = matrix()
        for k in keys:
            m.experiment(k)
        if profile is not None:
            m.profile(profile)
        st = store(create=False)
        return curves.curves_figure(st, m, keys, profile, ablation, window, _figure_out(out), band=band)

    _draw(build)


@plot_app.command("runs")
def plot_runs_cmd(
    run: Annotated[str, typer.Option("--run", "-r", help="run ids, comma-separated (e.g. 19,20,21)")],
    metric: Annotated[list[str] | None, typer.Option("--metric", "-m", help="metric name(s) (default: "
                                                                            "eval_300s/duty_cycle, eval_300s/rms_deg, "
                                                                            "train/episode_reward)")] = None,
    window: Annotated[int, typer.Option("--window", help="rolling mean over this many episodes (train/*)")] = 20,
    name: Annotated[str | None, typer.Option("--name", help="file name stem")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="directory (default <results>/figures)")] = None,
    band: Annotated[bool, typer.Option("--band/--lines", help="the runs of each trainer as their mean and a +-1 "
                                                              "std band (default: a line per run)")] = False,
) -> None:
    """Metrics of several runs over timesteps, colored by trainer (e.g. SB3 vs lean vs lockstep seeds)."""
    from capctl.report import run_curves

    def build():
        return run_curves.runs_figure(store(create=False), int_list(run, "--run"),
                                      tuple(metric) if metric else run_curves.RUN_METRICS, window,
                                      _figure_out(out), name, band=band)

    _draw(build)
