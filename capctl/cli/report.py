"""``capctl report`` and ``capctl plot``: the paper's tables and figures from the results database.

Reports only read the database (and the sha256-checked trace artifacts); they never train or
evaluate and never import torch or MuJoCo. A row or panel whose runs are missing is not printed:
the missing runs are listed with the commands that make them.
"""

from __future__ import annotations

import shlex
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

import typer

from capctl.cli.app import app, console, err_console, fail, int_list, matrix, results_dir, state, store
from capctl.errors import CapctlError, UserError

plot_app = typer.Typer(help="Figures: alpha(t) traces and learning curves.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")


def _exps(text: str | None) -> list[str] | None:
    if text is None:
        return None
    keys = [t.strip() for t in text.split(",") if t.strip()]
    if not keys:
        raise UserError("--exp needs at least one experiment id (e.g. 1 or 2,3,4)")
    return keys


def global_options() -> str:
    """This command's global options that a suggested command needs to reach the same database and
    matrix (``--results``, ``--db``, ``--experiments``; one set through its environment variable is
    inherited, and left out). A password in a ``--db`` URL is masked."""
    import os

    opts = []
    if state.experiments and os.environ.get("CAPCTL_EXPERIMENTS") != str(state.experiments):
        opts.append(f"--experiments {shlex.quote(str(state.experiments))}")
    if state.results is not None and os.environ.get("CAPCTL_RESULTS") != str(state.results):
        opts.append(f"--results {shlex.quote(str(state.results))}")
    if state.db and os.environ.get("CAPCTL_DB") != state.db:
        from capctl.store.db import password_hidden

        # masked: shown, not for typing as it is; not a URL SQLAlchemy reads: shown as given
        url = password_hidden(state.db) or shlex.quote(state.db)
        opts.append(f"--db {url}")
    return " ".join(opts)


def with_globals(cmd: str) -> str:
    """``capctl X ...`` with this command's global options: ``capctl --db URL X ...``."""
    opts = global_options()
    if not opts or not cmd.startswith("capctl "):
        return cmd
    return f"capctl {opts} {cmd[len('capctl '):]}"


def _localized(missing):
    """The missing entries with their commands carrying this command's global options."""
    from dataclasses import replace

    return [replace(m, commands=tuple(with_globals(c) for c in m.commands)) for m in missing]


def print_missing(missing, *, to_stderr: bool = False) -> None:
    """The missing runs as a list, each with the commands that make it (with this command's global options)."""
    if not missing:
        return
    from rich.markup import escape

    con = err_console if to_stderr else console
    con.print(f"[bold yellow]Missing runs ({len(missing)})[/]: run these, then report again", highlight=False,
              soft_wrap=True)
    for m in _localized(missing):
        con.print(escape(f"  - experiment {m.exp}, {m.row}: {m.reason}"), highlight=False, soft_wrap=True)
        for c in m.commands:
            con.print(f"      [cyan]{escape(c)}[/]", highlight=False, soft_wrap=True)


def _exp_spec(keys) -> str:
    """Experiment keys as ``capctl queue --exp`` reads them: runs of integers as ranges (``2-14,11:1e-2``)."""
    nums = sorted({int(k) for k in keys if str(k).isdigit()})
    parts, i = [], 0
    while i < len(nums):
        j = i
        while j + 1 < len(nums) and nums[j + 1] == nums[j] + 1:
            j += 1
        parts.append(str(nums[i]) if j == i else f"{nums[i]}-{nums[j]}" if j > i + 1 else f"{nums[i]},{nums[j]}")
        i = j + 1
    return ",".join(parts + [k for k in dict.fromkeys(keys) if not str(k).isdigit()])


def _queue_options() -> set[str]:
    """The option names ``capctl queue`` has (whether it can queue a report's missing runs itself)."""
    import typer.main

    try:
        cmd = typer.main.get_command(app)
        q = cmd.commands.get("queue") if hasattr(cmd, "commands") else None
    except Exception:  # noqa: BLE001
        return set()
    return {o for p in (q.params if q is not None else []) for o in getattr(p, "opts", [])}


def _args(selectors: dict[str, str | None], keep=lambda opt: True) -> list[str]:
    return [opt if val is None else f"{opt} {val}" for opt, val in selectors.items() if keep(opt)]


def missing_summary(missing, selectors: dict[str, str | None], profile: str | None,
                    ablation: str | None = None) -> str:
    """One line: how many runs are missing, the command that lists them and the one that queues them.

    ``selectors``: the report's own options (``{"--table": "3"}``, ``{"--baseline": None}``), to
    print the same report with ``--missing``; ``capctl queue`` gets those of them it knows."""
    n = len(missing)
    prof = [f"--profile {profile}"] if profile else []
    listing = with_globals(" ".join(["capctl report", *_args(selectors), *prof, "--missing"]))
    head = f"{n} run{'s' if n != 1 else ''} missing: `{listing}` lists them, "
    qopts = _queue_options()
    if "--missing" in qopts:  # the queue makes exactly what a report lacks
        queue = with_globals(" ".join(["capctl queue --missing", *_args(selectors, lambda o: o in qopts), *prof]))
        return head + f"`{queue}` queues them"
    abl = [f"--ablations {ablation}"] if ablation else []
    queue = with_globals(" ".join(["capctl queue --exp", _exp_spec([m.exp for m in missing]), *abl, *prof]))
    return head + f"`{queue}` then `{with_globals('capctl run')}` makes them"


def _print_summary(missing, selectors: dict[str, str | None], profile: str | None, ablation: str | None = None,
                   to_stderr: bool = False) -> None:
    if not missing:
        return
    from rich.markup import escape

    con = err_console if to_stderr else console
    con.print(f"[yellow]{escape(missing_summary(missing, selectors, profile, ablation))}[/]", highlight=False,
              soft_wrap=True)


def _emit(df, fmt: str, out: Path | None, selectors: dict[str, str | None] | None = None,
          ablation: str | None = None, full: bool = False) -> None:
    """The rows first, then one line on what is missing (``full``: the whole list instead).

    A file (``--out``) holds the whole list (markdown, LaTeX comments); on stdout, markdown and
    LaTeX carry it only with ``--missing``, and CSV never (its summary or list goes to stderr)."""
    from capctl.report import tables

    missing = df.attrs.get("missing", [])
    prof = df.attrs.get("profile")

    def tail(to_stderr: bool = False) -> None:
        if full:
            print_missing(missing, to_stderr=to_stderr)
        else:
            _print_summary(missing, selectors or {}, prof, ablation, to_stderr=to_stderr)

    if out is not None:
        local = df.copy()
        local.attrs.update(df.attrs)
        local.attrs["missing"] = _localized(missing)
        text = tables.render(local, fmt)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
        console.print(f"wrote {out} ({len(df)} rows, {fmt})", highlight=False, soft_wrap=True)
        tail()
        return
    if fmt == "rich":
        console.print(tables.rich_table(df))
        for note in df.attrs.get("notes", []):
            console.print(f"[dim]{note}[/]", highlight=False)
        tail()
        return
    local = df.copy()
    local.attrs.update(df.attrs)
    local.attrs["missing"] = _localized(missing) if full and fmt != "csv" else []
    sys.stdout.write(tables.render(local, fmt))
    sys.stdout.flush()
    if fmt == "csv" or not full:  # stdout stays parseable: the summary (or, for csv, the list) goes to stderr
        tail(to_stderr=True)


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

    try:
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
                index = write_all(st, m, outdir, profile)
                console.print(f"wrote {index} (tables under {outdir / 'tables'}, figures under "
                              f"{outdir / 'figures'})", highlight=False, soft_wrap=True)
                return
            if table is not None:
                df = tables.paper_table(st, m, table, profile=profile, paper=paper)
            elif baseline:
                df = tables.baseline_table(st, m, profile=profile, exps=exps)
            else:
                df = tables.ablation_table(st, m, ablation, profile=profile, exps=exps)
    except CapctlError as exc:
        fail(exc)
    args = _selectors(table, baseline, ablation, exp)
    if df.empty:
        from rich.markup import escape

        console.print(f"[bold]{escape(df.attrs.get('title', ''))}[/]: no row yet.", highlight=False, soft_wrap=True)
        if missing:
            print_missing(df.attrs.get("missing", []))
        else:
            _print_summary(df.attrs.get("missing", []), args, df.attrs.get("profile"), ablation)
        raise typer.Exit(code=1)
    _emit(df, fmt, out, args, ablation, full=missing)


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


# ------------------------------------------------------------------------------------ report --all
def write_all(st, m, outdir: Path, profile: str | None) -> Path:
    """Every table (markdown + csv), every figure the database supports, and ``outdir/index.md``."""
    from capctl import __version__
    from capctl.report import plots, tables

    cat = tables.Catalog(st, m)
    prof, how = tables.resolve_profile(cat, profile)
    tdir, fdir = outdir / "tables", outdir / "figures"
    tdir.mkdir(parents=True, exist_ok=True)
    fdir.mkdir(parents=True, exist_ok=True)

    frames = [tables.table1(m)] + [tables.paper_table(cat, m, n, profile=prof, paper=True)
                                   for n in sorted(tables.PAPER_TABLES)]
    frames.append(tables.baseline_table(cat, m, profile=prof))
    frames += [tables.ablation_table(cat, m, kind, profile=prof) for kind in tables.ABLATIONS]

    lines = ["# capctl report", "",
             f"Database `{st.url}`, experiments `{m.path.name}`, {how}; capctl {__version__}, "
             f"written {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}.", "",
             "Every number is a mean over the six evaluation initial states (RMS, max, min in deg; duty cycle = "
             "fraction of T within 10 deg). Tables 2-6 print the paper's value and the difference "
             "(measured - paper) beside each measured one. What the tables and figures still lack, and the "
             "commands that make it: [missing.md](missing.md).", "", "## Tables", ""]
    eval_ids: list[int] = []
    todo = ["# Missing runs", "", f"What the report under `{outdir}` lacks ({how}), and the commands that make it.",
            ""]
    for df in frames:
        name = df.attrs["name"]
        missing = _localized(df.attrs.get("missing", []))
        full = df.copy()
        full.attrs.update(df.attrs)
        full.attrs["missing"] = missing
        rows_only = df.copy()
        rows_only.attrs.update(df.attrs)
        rows_only.attrs["missing"] = []
        (tdir / f"{name}.md").write_text(tables.render(full, "markdown"), encoding="utf-8")
        (tdir / f"{name}.csv").write_text(tables.render(df, "csv"), encoding="utf-8")
        lines += [f"### {df.attrs['title']}", "", tables.render(rows_only, "markdown").split("\n", 2)[2].rstrip(),
                  ""]
        if missing:  # the rows first, then one line on what is missing; the list in missing.md
            lines += [f"_{missing_summary(missing, _frame_selectors(name), prof, _frame_ablation(name))}: "
                      f"[the list](missing.md#{name})_", ""]
            todo += [f'<a id="{name}"></a>', "", f"## {df.attrs['title']}", ""]
            todo += [_missing_md(mi) for mi in missing] + [""]
        lines += [f"[csv](tables/{name}.csv) · [markdown](tables/{name}.md)", ""]
        if "evals" in df.columns:
            for cell in df["evals"]:
                eval_ids += [int(x) for x in str(cell).split() if x.isdigit()]

    figures: list[tuple[str, plots.Figure]] = []
    skipped: list[str] = []
    for eid in dict.fromkeys(eval_ids):
        try:
            figures.append(("Evaluations: alpha(t) from the six initial states", plots.trace_figure(cat, m, eid, fdir)))
        except CapctlError as exc:
            skipped.append(f"trace of evaluation run {eid} ({exc})")
    for group in plots.GROUPS:
        lacking = []
        for role in plots.ROLES:
            try:
                figures.append(("Experiment groups", plots.group_figure(cat, m, group, role, prof, fdir)))
            except tables.NothingToReport:
                lacking.append(role)
        if lacking:
            skipped.append(f"group {group} ({', '.join(lacking)})")
    curve_sets: list[tuple[str | None, list[str]]] = [(None, list(tables.LEARNER_EXPERIMENTS))]
    curve_sets += [(kind, list(tables.ABLATIONS[kind][0])) for kind in ("algo", "learner", "expert-buffer")]
    for abl, keys in curve_sets:
        try:
            figures.append(("Learning curves", plots.curves_figure(cat, m, keys, prof, abl, out_dir=fdir, band=True)))
        except tables.NothingToReport:
            skipped.append(f"curves ({abl or 'learner vs expert'})")

    lines += ["## Figures", ""]
    section = None
    fig_todo: list[str] = []
    for sec, fig in figures:
        if sec != section:
            lines += [f"### {sec}", ""]
            section = sec
        png = fig.paths[0].relative_to(outdir).as_posix()
        pdf = fig.paths[1].relative_to(outdir).as_posix() if len(fig.paths) > 1 else None
        lines += [f"![{fig.title}]({png})", "", f"_{fig.title}_" + (f" ([pdf]({pdf}))" if pdf else ""), ""]
        if fig.missing:
            n = len(fig.missing)
            lines += [f"_Not drawn: {n} panel{'s' if n != 1 else ''} or line{'s' if n != 1 else ''} whose runs are "
                      f"missing ([the list](missing.md#figures))._", ""]
            fig_todo += [f"### {fig.title}", ""] + [_missing_md(mi) for mi in _localized(fig.missing)] + [""]
    if not figures:
        lines += ["_No figure yet: no evaluated run in this profile._", ""]
    if skipped:
        lines += [f"_Not drawn for want of any evaluated or trained run: {'; '.join(skipped)}._", ""]
    if fig_todo:
        todo += ['<a id="figures"></a>', "", "## Figures", ""] + fig_todo
    (outdir / "missing.md").write_text("\n".join(todo).rstrip() + "\n", encoding="utf-8")
    index = outdir / "index.md"
    index.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    return index


def _frame_selectors(name: str) -> dict[str, str | None]:
    """A report frame's name (``table3``, ``baseline``, ``ablation-algo``) as the report's options."""
    if name.startswith("table"):
        return {"--table": name[len("table"):]}
    if name.startswith("ablation-"):
        return {"--ablation": name[len("ablation-"):]}
    return {f"--{name}": None}


def _frame_ablation(name: str) -> str | None:
    return name[len("ablation-"):] if name.startswith("ablation-") else None


def _missing_md(mi) -> str:
    cmds = ", then ".join(f"`{c}`" for c in mi.commands)
    return f"- experiment {mi.exp}, {mi.row}: {mi.reason}" + (f": {cmds}" if cmds else "")


# ------------------------------------------------------------------------------------ capctl plot
def _figure_out(out: Path | None) -> Path:
    return out if out is not None else results_dir() / "figures"


def _draw(build) -> None:
    """Make a figure with ``build()`` and say where it went; nothing to draw: the missing runs, exit 1."""
    from capctl.report import tables

    try:
        fig = build()
    except tables.NothingToReport as exc:
        console.print(str(exc), style="bold", highlight=False, markup=False, soft_wrap=True)
        print_missing(exc.missing)
        raise typer.Exit(code=1) from None
    except CapctlError as exc:
        fail(exc)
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
    from capctl.report import plots

    def build():
        if (run is None) == (exp_group is None):
            raise UserError("give either --run ID or --exp-group NAME")
        if exp_group is not None and exp_group not in plots.GROUPS:
            raise UserError(f"unknown experiment group {exp_group!r}; known: {', '.join(plots.GROUPS)}")
        if role not in plots.ROLES:
            raise UserError(f"unknown role {role!r}; known: {', '.join(plots.ROLES)}")
        m = matrix()
        if profile is not None:
            m.profile(profile)
        st = store(create=False)
        if run is not None:
            return plots.trace_figure(st, m, run, _figure_out(out))
        else:
            return plots.group_figure(st, m, exp_group, role, profile, _figure_out(out))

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
    from capctl.report import plots

    def build():
        keys = _exps(exp)
        if ablation is not None and ablation not in plots.CURVE_ABLATIONS and ablation != "reward":
            raise UserError(f"unknown ablation {ablation!r}; known: algo, learner, expert-buffer")
        m = matrix()
        for k in keys:
            m.experiment(k)
        if profile is not None:
            m.profile(profile)
        st = store(create=False)
        return plots.curves_figure(st, m, keys, profile, ablation, window, _figure_out(out), band=band)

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
    from capctl.report import plots

    def build():
        return plots.runs_figure(store(create=False), int_list(run, "--run"),
                                 tuple(metric) if metric else plots.RUN_METRICS, window, _figure_out(out), name,
                                 band=band)

    _draw(build)
