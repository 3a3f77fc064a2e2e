"""``capctl experiments``: the matrix as a table."""

from __future__ import annotations

from rich.table import Table

from capctl.cli.app import app, console, fail, matrix
from capctl.errors import CapctlError


@app.command("experiments")
def experiments_cmd() -> None:
    """List the experiments of experiments.toml (the paper's Table 1)."""
    try:
        m = matrix()
    except CapctlError as exc:
        fail(exc)
    t = Table(title=f"Experiments ({m.path})")
    t.add_column("exp", justify="right")
    t.add_column("description")
    t.add_column("perturbations")
    t.add_column("T (s)", justify="right")
    for name in m.profiles:
        t.add_column(f"{name} steps", justify="right")
    for e in m.experiments:
        t.add_row(e.key, e.description, ", ".join(e.perturbations) or "-", f"{e.eval_horizon_s:g}",
                  *[f"{p.budget(e.timesteps):,}" for p in m.profiles.values()])
    console.print(t)
