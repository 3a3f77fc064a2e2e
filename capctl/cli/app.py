"""Root typer app; command groups are mounted from their modules."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from capctl.errors import CapctlError, UserError

app = typer.Typer(
    name="capctl",
    help="Learned attitude control of the CAPSTONE CubeSat: experts, learners, evaluations, reports.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


class State:
    """Options shared by every command (set by the root callback)."""

    experiments: Path | None = None
    results: Path = Path("results")
    db: str | None = None


state = State()


@app.callback()
def _root(
    experiments: Annotated[Path | None, typer.Option(
        "--experiments", "-f", envvar="CAPCTL_EXPERIMENTS",
        help="experiments.toml to use (default ./experiments.toml)")] = None,
    results: Annotated[Path, typer.Option("--results", envvar="CAPCTL_RESULTS",
                                          help="directory for the database, artifacts and figures")] = Path("results"),
    db: Annotated[str | None, typer.Option("--db", envvar="CAPCTL_DB",
                                           help="SQLAlchemy URL of the results database "
                                                "(default sqlite:///<results>/capctl.db)")] = None,
) -> None:
    state.experiments = experiments
    state.results = results
    state.db = db


def matrix():
    """The validated experiment matrix for this invocation."""
    from capctl.config import load_matrix

    return load_matrix(state.experiments)


def store():
    """The results database for this invocation (created on first use)."""
    from capctl.store.db import Store, default_db_url

    return Store(state.db or default_db_url(state.results), results_dir=state.results)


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
        err_console.print("interrupted: the run is marked interrupted; continue it with --resume")
        raise typer.Exit(code=130) from None


def int_list(text: str, option: str) -> list[int]:
    """An option's comma-separated integers (``0,1,2``); one clear error otherwise."""
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UserError(f"{option} must be comma-separated integers, got {text!r}") from None


def fail(exc: CapctlError) -> None:
    err_console.print(f"[bold red]Error:[/] {exc}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=exc.exit_code)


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
    except CapctlError as exc:  # raised outside a command body
        err_console.print(f"[bold red]Error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
