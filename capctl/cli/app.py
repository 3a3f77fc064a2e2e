"""Root typer app; command groups are mounted from their modules."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from capctl.errors import CapctlError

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


state = State()


@app.callback()
def _root(
    experiments: Annotated[Path | None, typer.Option("--experiments", "-f", envvar="CAPCTL_EXPERIMENTS",
                                                     help="experiments.toml to use (default ./experiments.toml)")] = None,
    results: Annotated[Path, typer.Option("--results", envvar="CAPCTL_RESULTS",
                                          help="directory for artifacts and figures")] = Path("results"),
) -> None:
    state.experiments = experiments
    state.results = results


def matrix():
    """The validated experiment matrix for this invocation."""
    from capctl.config import load_matrix

    return load_matrix(state.experiments)


def fail(exc: CapctlError) -> None:
    err_console.print(f"[bold red]Error:[/] {exc}", highlight=False)
    raise typer.Exit(code=exc.exit_code)


from capctl.cli import evaluate as _evaluate  # noqa: E402,F401  (registers commands)
from capctl.cli import experiments as _experiments  # noqa: E402,F401


def main() -> None:
    """Console-script entry point."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        app()
    except CapctlError as exc:  # raised outside a command body
        err_console.print(f"[bold red]Error:[/] {exc}", highlight=False)
        sys.exit(exc.exit_code)
