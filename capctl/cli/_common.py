"""What several commands show or check the same way: suggested commands with this invocation's
global options, a report's rows and its missing runs, an evaluation's table, option checks that name
the flag.

Command modules import from here and from :mod:`capctl.cli.app` only, never from one another
(``tests/test_layout.py``): what one command reuses of another's work is a library function, shown
through a helper here.
"""

from __future__ import annotations

import math
import shlex
import sys
from pathlib import Path

from rich.table import Table

from capctl.cli.app import app, console, err_console, progress_bar, results_dir, state
from capctl.errors import UserError


# ------------------------------------------------------------------------------- suggested commands
def global_options(database: bool = True) -> str:
    """This command's global options that a suggested command needs to reach the same database and
    matrix (``--results``, ``--db``, ``--experiments``; one set through its environment variable is
    inherited, and left out). A password in a ``--db`` URL is masked. ``database=False``: the
    matrix's alone (a suggested command that writes, where this database is a results bundle)."""
    import os

    opts = []
    if state.experiments and os.environ.get("CAPCTL_EXPERIMENTS") != str(state.experiments):
        opts.append(f"--experiments {shlex.quote(str(state.experiments))}")
    if not database:
        return " ".join(opts)
    if state.results is not None and os.environ.get("CAPCTL_RESULTS") != str(state.results):
        opts.append(f"--results {shlex.quote(str(state.results))}")
    if state.db and os.environ.get("CAPCTL_DB") != state.db:
        from capctl.store.db import password_hidden

        # masked: shown, not for typing as it is; not a URL SQLAlchemy reads: shown as given
        url = password_hidden(state.db) or shlex.quote(state.db)
        opts.append(f"--db {url}")
    return " ".join(opts)


#: the commands that only read a database (``runs resume`` and ``runs select`` excepted): a suggested one of them may
#: name a results bundle, which every other refuses (:func:`capctl.cli.app.refuse_bundle`)
READING = ("runs", "report", "plot", "status", "experiments", "export")


def writes(cmd: str) -> bool:
    """Whether a suggested ``capctl X ...`` writes runs or jobs (not one of :data:`READING`)."""
    words = cmd.split()[1:3]
    return not words or words[0] not in READING or words[:2] in (["runs", "resume"], ["runs", "select"])


def with_globals(cmd: str) -> str:
    """``capctl X ...`` with this command's global options: ``capctl --db URL X ...``. One that names
    its own (``capctl --results DIR ...``) is left as it is. Where this database is a results bundle,
    a command that writes gets no database option: it makes its runs in the working database
    (``capctl export --out`` adds them to the bundle; :func:`bundle_note`)."""
    from capctl.cli.app import bundle_in_use

    if not cmd.startswith("capctl ") or cmd[len("capctl "):].startswith("--"):
        return cmd
    opts = global_options(database=not (writes(cmd) and bundle_in_use() is not None))
    return f"capctl {opts} {cmd[len('capctl '):]}" if opts else cmd


def bundle_note() -> str | None:
    """Where this database is a results bundle: how the runs a report lacks reach it (the commands
    that make them, as :func:`with_globals` gives them, write to the working database)."""
    from capctl.cli.app import bundle_in_use

    d = bundle_in_use()
    if d is None:
        return None
    return (f"{d} is a results bundle: the commands that make runs write to the working database "
            f"(results/ by default; `capctl import {d}` into it first, so that what the bundle holds is not "
            f"made again), and `capctl export --out {d} --queued` (or `--run ID`) adds them to the bundle "
            "(docs/bundles.md)")


def _localized(missing):
    """The missing entries with their commands carrying this command's global options."""
    from capctl.report.site import localized

    return localized(missing, with_globals)


def queue_options() -> set[str]:
    """The option names ``capctl queue`` has (whether it can queue a report's missing runs itself)."""
    import typer.main

    try:
        cmd = typer.main.get_command(app)
        q = cmd.commands.get("queue") if hasattr(cmd, "commands") else None
    except Exception:  # noqa: BLE001
        return set()
    return {o for p in (q.params if q is not None else []) for o in getattr(p, "opts", [])}


def missing_summary(missing, selectors: dict[str, str | None], profile: str | None,
                    ablation: str | None = None) -> str:
    """:func:`capctl.report.site.missing_summary` with this command's global options."""
    from capctl.report import site

    return site.missing_summary(missing, selectors, profile, ablation, localize=with_globals,
                                queue_options=queue_options())


def write_report_dir(st, m, outdir: Path, profile: str | None) -> Path:
    """``report --all``: :func:`capctl.report.site.write_all` with this command's global options."""
    from capctl.report import site

    return site.write_all(st, m, outdir, profile, localize=with_globals, queue_options=queue_options(),
                          note=bundle_note())


# ------------------------------------------------------------------------------- a report's rows
def print_missing(missing, *, to_stderr: bool = False) -> None:
    """The missing runs as a list, each with the commands that make it (with this command's global options)."""
    if not missing:
        return
    from rich.markup import escape

    con = err_console if to_stderr else console
    con.print(f"[bold yellow]Missing runs ({len(missing)})[/]: run these, then report again", highlight=False,
              soft_wrap=True)
    note = bundle_note()
    if note:
        con.print(escape(f"  ({note})"), highlight=False, soft_wrap=True)
    for m in _localized(missing):
        con.print(escape(f"  - experiment {m.exp}, {m.row}: {m.reason}"), highlight=False, soft_wrap=True)
        for c in m.commands:
            con.print(f"      [cyan]{escape(c)}[/]", highlight=False, soft_wrap=True)


def _print_summary(missing, selectors: dict[str, str | None], profile: str | None, ablation: str | None = None,
                   to_stderr: bool = False) -> None:
    if not missing:
        return
    from rich.markup import escape

    con = err_console if to_stderr else console
    con.print(f"[yellow]{escape(missing_summary(missing, selectors, profile, ablation))}[/]", highlight=False,
              soft_wrap=True)


def show_frame(df, fmt: str = "rich", out: Path | None = None, selectors: dict[str, str | None] | None = None,
               ablation: str | None = None, full: bool = False) -> bool:
    """A report's rows, then one line on what is missing (``full``: the whole list instead); False
    when it has no row yet (said, with what is missing).

    A file (``out``) holds the whole list (markdown, LaTeX comments); on stdout, markdown and
    LaTeX carry it only with ``full``, and CSV never (its summary or list goes to stderr)."""
    from capctl.report import tables

    missing = df.attrs.get("missing", [])
    prof = df.attrs.get("profile")

    def tail(to_stderr: bool = False) -> None:
        if full:
            print_missing(missing, to_stderr=to_stderr)
        else:
            _print_summary(missing, selectors or {}, prof, ablation, to_stderr=to_stderr)

    if df.empty:
        from rich.markup import escape

        console.print(f"[bold]{escape(df.attrs.get('title', ''))}[/]: no row yet.", highlight=False, soft_wrap=True)
        tail()
        return False
    if out is not None:
        local = df.copy()
        local.attrs.update(df.attrs)
        local.attrs["missing"] = _localized(missing)
        text = tables.render(local, fmt)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
        console.print(f"wrote {out} ({len(df)} rows, {fmt})", highlight=False, soft_wrap=True)
        tail()
        return True
    if fmt == "rich":
        from rich.markup import escape

        console.print(tables.rich_table(df))
        for note in df.attrs.get("notes", []):
            console.print(f"[dim]{escape(note)}[/]", highlight=False)
        tail()
        return True
    local = df.copy()
    local.attrs.update(df.attrs)
    local.attrs["missing"] = _localized(missing) if full and fmt != "csv" else []
    sys.stdout.write(tables.render(local, fmt))
    sys.stdout.flush()
    if fmt == "csv" or not full:  # stdout stays parseable: the summary (or, for csv, the list) goes to stderr
        tail(to_stderr=True)
    return True


# ------------------------------------------------------------------------------- an evaluation
def evaluate_and_show(st, m, *, exp: str | None = None, controller: str | None = None, run: int | None = None,
                      profile: str | None = None, horizon: float | None = None, force: bool = False,
                      step: int | None = None, plot: bool = True) -> None:
    """Evaluate (:func:`capctl.pipeline.evaluate`, or find the stored evaluation), print its table and
    write its figure: what ``capctl evaluate`` shows, for every command that evaluates (``train
    expert``, ``imitate``)."""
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
        from capctl.report import traces

        stem = traces.trace_stem(results_dir() / "figures", m.experiment(ev.experiment.key).label, out.label)
        png = stem.with_name(stem.name + ".png")
        if out.reused or not png.exists():  # a new evaluation's figure is the pipeline's; a stored one's, drawn here
            png = traces.evaluation_figure(st, out.run_id, stem.parent).paths[0]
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


# ------------------------------------------------------------------------------- option checks
def split_items(text: str, what: str) -> list[str]:
    """An option's comma-separated items, none empty, none repeated (one clear error otherwise)."""
    items = [t.strip() for t in text.split(",")]
    if not all(items):
        raise UserError(f"{what}: empty item in {text!r}")
    if len(set(items)) != len(items):
        raise UserError(f"{what}: repeated item in {text!r}")
    return items


def check_positive(option: str, value: int | float | None) -> None:
    """``option`` (when given) must be > 0."""
    if value is not None and value <= 0:
        raise UserError(f"{option} must be > 0")


def check_seed(option: str, seed: int) -> None:
    """A seed in numpy's and torch's seeding range, checked before any row is written."""
    if not 0 <= seed < 2**32:
        raise UserError(f"{option} must be in [0, 2**32), got {seed}")


def check_horizon(horizon: float | None) -> None:
    """``--horizon`` (when given): a finite number of seconds > 0."""
    if horizon is None:
        return
    if not math.isfinite(horizon):
        raise UserError(f"--horizon must be a finite number of seconds > 0, got {horizon}")
    if horizon <= 0:
        raise UserError("--horizon must be > 0")


def check_timing(stale_after: float, heartbeat: float) -> None:
    """``--stale-after`` and ``--heartbeat``: :func:`capctl.queue.check_timing`, naming the options."""
    from capctl.queue import check_timing as check

    check(stale_after, heartbeat, names=("--stale-after", "--heartbeat"))


def selection_note(sel: dict | None) -> str:
    """`` Its model: ...`` of a run that selected the weights it hands on (``model_selection``,
    ``learner_selection``); empty for one that hands on its final weights."""
    if sel is None:
        return ""
    v = sel["validation"]
    return (" Its model: the final one" if sel["selected_step"] == sel["final_step"] else
            f" Its model: the weights at step {sel['selected_step']:,}") + (
        f" (best from the validation states: duty {v['duty_cycle']:.3f}, RMS {v['rms_deg']:.1f} deg).")
