"""``capctl experiments``: the matrix as a table."""

from __future__ import annotations

from pathlib import Path

from rich.table import Table

from capctl.cli.app import app, console, fail, matrix, state
from capctl.errors import CapctlError


def _existing_runs() -> dict:
    """Run counts from the results database, if one exists (never creates one)."""
    from capctl.store import repo
    from capctl.store.db import Store, default_db_url

    url = state.db or default_db_url(state.results)
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists():
        return {}
    try:
        st = Store(url, results_dir=state.results, create=False)
    except CapctlError:
        return {}
    try:
        return repo.run_counts(st)
    finally:
        st.dispose()


def _runs_cell(counts: dict) -> str:
    parts = []
    for kind in ("expert", "rollout", "learner", "evaluation"):
        by = counts.get(kind)
        if by:
            done = by.get("finished", 0)
            other = sum(by.values()) - done
            parts.append(f"{kind} {done}" + (f" (+{other} unfinished)" if other else ""))
    return ", ".join(parts) or "-"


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
    t.add_column("finished runs")
    counts = _existing_runs()
    for e in m.experiments:
        t.add_row(e.key, e.description, ", ".join(e.perturbations) or "-", f"{e.eval_horizon_s:g}",
                  *[f"{p.budget(e.timesteps):,}" for p in m.profiles.values()], _runs_cell(counts.get(e.key, {})))
    console.print(t)
