"""Root typer app; command groups are mounted from their modules."""

from __future__ import annotations

import errno
import math
import os
import shlex
import sys
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from typer.core import TyperGroup

from capctl.errors import CapctlError, UserError

console = Console()
err_console = Console(stderr=True)

#: OS errors that a bad path or permission causes: one line and exit 2, as bad input
_PATH_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENOENT}


def finite(option: str, minimum: float | None = None):
    """A typer callback for a float option: refuses ``inf``, ``nan`` (and values below ``minimum``) as
    one line, exit 2, as every number capctl reads."""
    def check(value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise UserError(f"{option} must be a finite number, got {value}")
        if value is not None and minimum is not None and value < minimum:
            raise UserError(f"{option} must be >= {minimum:g}, got {value:g}")
        return value

    return check


class _Edge(TyperGroup):
    """The CLI's one edge: every command runs inside it.

    A :class:`CapctlError` (or a path that cannot be read or written) ends as one line and its exit
    code; whatever the failure, a run this process left ``running`` (one that failed while being set
    up) is marked failed (interrupted, for Ctrl-C and SIGTERM) with the error, so no row is orphaned.
    """

    def invoke(self, ctx):
        try:
            out = super().invoke(ctx)
            _announce()
            return out
        except CapctlError as exc:  # the one place a CapctlError becomes its line and exit code
            raise typer.Exit(code=_report_error(exc)) from None
        except OSError as exc:
            _end_own_runs("failed", "".join(traceback.format_exception_only(exc)).strip())
            if exc.errno not in _PATH_ERRNOS:
                raise
            where = f" {exc.filename}" if exc.filename else ""
            err_console.print(f"[bold red]Error:[/] cannot use{where}: {exc.strerror}", highlight=False,
                              soft_wrap=True)
            raise typer.Exit(code=2) from None
        except KeyboardInterrupt:
            _end_own_runs("interrupted", "interrupted (Ctrl-C or SIGTERM)")
            _announce()
            raise
        except typer.Exit:
            if not state.failed:  # a command's own exit (1: nothing to print, 130: interrupted), no error
                _announce()
            raise
        except Exception as exc:
            _end_own_runs("failed", "".join(traceback.format_exception_only(exc)).strip())
            raise


app = typer.Typer(
    name="capctl",
    help="Learned attitude control of the CAPSTONE CubeSat: experts, learners, evaluations, reports.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=_Edge,
)


class State:
    """Options shared by every command (set by the root callback)."""

    experiments: Path | None = None
    results: Path | None = None  # --results (or CAPCTL_RESULTS) as given; None: results/ next to the matrix
    db: str | None = None
    opened: list = []  # the stores this invocation opened (to close out its orphaned runs on failure)
    tensorboard: Path | None = None  # --tensorboard DIR of a training command: every store it opens mirrors to it
    mirrors: list = []
    created: list[str] = []  # the databases this invocation created (said once, when it ends without an error)
    failed = False


state = State()


def _end_own_runs(status: str, error: str) -> None:
    """Mark the runs this process left running (in the stores it opened) ``status``, with the error."""
    from capctl.store import repo

    for st in state.opened:
        if st.read_only:
            continue
        try:
            repo.end_own_runs(st, status, error)
        except Exception:  # the database may be what failed; nothing more can be done here
            pass
        finally:
            st.dispose()  # its connections closed (SQLite's -wal and -shm files with them)


def _announce() -> None:
    """Say where the databases this invocation created are (stderr, one line each), once."""
    for where in state.created:
        err_console.print(f"new results database: {where}", highlight=False, soft_wrap=True)
    state.created = []


@app.callback()
def _root(
    experiments: Annotated[Path | None, typer.Option(
        "--experiments", "-f", envvar="CAPCTL_EXPERIMENTS",
        help="experiments.toml to use (default ./experiments.toml)")] = None,
    results: Annotated[Path | None, typer.Option(
        "--results", envvar="CAPCTL_RESULTS",
        help="directory for the database, artifacts and figures (default: results/ next to the "
             "experiments.toml in use)")] = None,
    db: Annotated[str | None, typer.Option("--db", envvar="CAPCTL_DB",
                                           help="SQLAlchemy URL of the results database "
                                                "(default sqlite:///<results>/capctl.db)")] = None,
) -> None:
    from capctl.provenance import git_commit

    git_commit()  # read once, as the process starts: the commit of the code it loaded, not of a later checkout
    state.experiments = experiments
    state.results = results
    state.db = db
    state.opened = []
    state.tensorboard, state.mirrors = None, []
    state.created, state.failed = [], False


def matrix():
    """The validated experiment matrix for this invocation."""
    from capctl.config import load_matrix

    return load_matrix(state.experiments)


def results_dir() -> Path:
    """This invocation's results directory: ``--results`` (or ``CAPCTL_RESULTS``), else ``results/``
    next to the ``experiments.toml`` in use, so every command finds the same database wherever it is
    typed (relative to the working directory when it lies below it: ``results`` from the repository root)."""
    if state.results is not None:
        return state.results
    toml = _matrix_file()
    if not toml.is_file():  # no matrix to stand beside (an install without one): the working directory's
        return Path("results")
    d = toml.resolve().parent / "results"
    try:
        return d.relative_to(Path.cwd().resolve())
    except ValueError:
        return d


def _matrix_file() -> Path:
    from capctl.config import default_matrix_path

    return Path(state.experiments or default_matrix_path())


def db_url() -> str:
    """This invocation's database URL: ``--db`` (or ``CAPCTL_DB``), else SQLite in :func:`results_dir`."""
    from capctl.store.db import default_db_url

    return state.db or default_db_url(results_dir())


def _looked_where() -> str:
    """How this invocation chose its database, for a message that says where it looked."""
    if state.db:
        return "from CAPCTL_DB" if os.environ.get("CAPCTL_DB") == state.db else "from --db"
    if state.results is not None:
        return "from CAPCTL_RESULTS" if os.environ.get("CAPCTL_RESULTS") == str(state.results) else "from --results"
    toml = _matrix_file()
    if not toml.is_file():
        return f"./results: no {toml} to stand beside"
    return f"results/ next to {toml.resolve()}"


def bundle_in_use(url: str | None = None) -> Path | None:
    """The results bundle this invocation's database (or ``url``) or results directory is, if either
    is one (a directory with a ``bundle.json``: ``capctl export``'s, docs/bundles.md), else None."""
    from capctl.store.bundle.rows import is_bundle
    from capctl.store.db import sqlite_path

    path = sqlite_path(url or db_url())
    for d in ([path.parent] if path is not None else []) + [results_dir()]:
        if is_bundle(d):
            return d
    return None


def refuse_bundle(url: str | None = None) -> None:
    """A command that writes runs refuses a results bundle, before anything is written: a bundle
    takes runs only through ``capctl export --out`` (models written once, no checkpoints or replay
    buffers, its ``bundle.json`` in step with its database), so runs are made in a working database
    that imported it, and exported into it from there."""
    d = bundle_in_use(url)
    if d is None:
        return
    raise UserError(f"{d} is a results bundle ({d / 'bundle.json'}): it is read in place and takes runs only "
                    "through an export, so nothing was written to it; make runs in a working database and "
                    f"export them into it: `capctl --results WORKDIR import {d}`, then this command with "
                    f"`--results WORKDIR`, then `capctl --results WORKDIR export --out {d} --run ID` "
                    "(docs/bundles.md)")


def store(create: bool = True, url: str | None = None, announce: bool = True, writes: bool | None = None):
    """The results database for this invocation. ``create``: made on first use (when it is new, its
    location is said on stderr as the command ends, unless it ends with an error: an error is one
    line); else (the read-only commands) one that does not exist is an error
    that says where it looked and how to point at another, and nothing is created. ``url``: another
    database than this invocation's (``import --db``); ``announce=False``: the command names the
    database itself (``import``: its one line of success). ``writes`` (default: ``create``): the
    command writes runs or jobs, so a results bundle is refused (:func:`refuse_bundle`)."""
    from capctl.store.db import Store, sqlite_path

    url = url or db_url()
    if create if writes is None else writes:
        refuse_bundle(url)
    path = sqlite_path(url)
    rd = results_dir()
    if not create and path is not None and not path.exists() and not (rd.exists() and not rd.is_dir()):
        raise UserError(f"no results database at {path} ({_looked_where()}); point at one with "
                        "--results DIR, --db URL or CAPCTL_DB")
    st = Store(url, results_dir=rd, create=create)
    state.opened.append(st)
    if state.tensorboard is not None:
        from capctl.tensorboard import TensorBoardMirror

        state.mirrors.append(TensorBoardMirror(st, state.tensorboard))
        st.metric_sinks.append(state.mirrors[-1])
    if st.created and announce:
        state.created.append(str(path.resolve()) if path is not None else st.url)
    return st


TENSORBOARD_HELP = ("also write the learning curves as TensorBoard scalars (SB3's logger) under DIR, one "
                    "directory per run, as they are recorded: tensorboard --logdir DIR")


@contextmanager
def tensorboard(directory: Path | None):
    """A training command's ``--tensorboard DIR``: checked (one line, exit 2) before anything runs; the
    curves of every run the command records mirrored to it; the writers closed, and where to look said."""
    if directory is None:
        yield
        return
    from capctl.tensorboard import check_directory

    state.tensorboard = check_directory(directory)
    try:
        yield
    finally:
        wrote = [d for mi in state.mirrors for d in mi.dirs.values()]
        for mi in state.mirrors:
            mi.close()
            if mi.error:
                err_console.print(f"tensorboard: stopped writing ({mi.error}); the database has every point",
                                  highlight=False, soft_wrap=True)
        if wrote:
            err_console.print(f"tensorboard: {len(wrote)} run(s) under {directory}; watch them with: "
                              f"tensorboard --logdir {shlex.quote(str(directory))}", highlight=False, soft_wrap=True)
        state.tensorboard, state.mirrors = None, []


def progress_bar(label: str):
    """A rich progress bar with steps/s and ETA; returns (context manager, update(done, total))."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TaskProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    class _Rate(TextColumn):
        def render(self, task):
            from rich.text import Text

            speed = task.finished_speed or task.speed
            return Text(f"{speed:,.0f} steps/s" if speed else "", style="cyan")

    bar = Progress(TextColumn(f"[bold]{label}[/]"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
                   _Rate(""), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=err_console)
    task = bar.add_task(label, total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return bar, update


def with_progress(label: str, work):
    """Run ``work(progress)`` under a progress bar; Ctrl-C says how to resume and exits 130."""
    bar, update = progress_bar(label)
    try:
        with bar:
            return work(update)
    except KeyboardInterrupt:
        _end_own_runs("interrupted", "interrupted (Ctrl-C or SIGTERM)")
        err_console.print("interrupted: the run is marked interrupted; continue it with --resume")
        raise typer.Exit(code=130) from None


def int_list(text: str, option: str) -> list[int]:
    """An option's comma-separated integers (``0,1,2``); one clear error otherwise."""
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UserError(f"{option} must be comma-separated integers, got {text!r}") from None


def _localized(message: str) -> str:
    """A message's quoted commands (`` `capctl ...` ``) with this command's --results, --db and
    --experiments, so the command it suggests reaches the same database."""
    import re

    from capctl.cli._common import with_globals

    return re.sub(r"`(capctl [^`]*)`", lambda mt: f"`{with_globals(mt.group(1))}`", message)


def _report_error(exc: CapctlError) -> int:
    """A :class:`CapctlError` at the edge: the runs this process left running failed with it, its one
    line on stderr (suggested commands with this invocation's global options); its exit code (2: bad
    input, 1: a failed run)."""
    state.failed = True
    _end_own_runs("failed", f"{type(exc).__name__}: {exc}")
    err_console.print(f"[bold red]Error:[/] {_localized(str(exc))}", highlight=False, soft_wrap=True)
    return exc.exit_code


from capctl.cli import evaluate as _evaluate  # noqa: E402,F401  (registers commands)
from capctl.cli import experiments as _experiments  # noqa: E402,F401
from capctl.cli import imitation as _imitation  # noqa: E402,F401
from capctl.cli import queue as _queue  # noqa: E402,F401
from capctl.cli import report as _report  # noqa: E402,F401
from capctl.cli import runs as _runs  # noqa: E402,F401
from capctl.cli import train as _train  # noqa: E402,F401


def main() -> None:
    """Console-script entry point."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        app()
    except CapctlError as exc:  # raised outside a command (while the root's options are read): the same line
        sys.exit(_report_error(exc))
