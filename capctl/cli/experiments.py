"""``capctl experiments``: the matrix as a table."""

from __future__ import annotations

from rich.table import Table

from capctl.cli.app import app, console, matrix, store
from capctl.errors import CapctlError


def _existing_runs() -> dict:
    """Run counts from the results database, if one exists (never creates one)."""
    from capctl.store import repo

    try:
        st = store(create=False)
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


def _steps(n: int) -> str:
    """A budget that fits a narrow column and is never cut: 2M, 600k, 1.5M, 600."""
    for unit, div in (("M", 1_000_000), ("k", 1_000)):
        if n >= div:
            v = n / div
            return f"{v:g}{unit}" if v == round(v, 1) else f"{n:,}"
    return str(n)


def _profile_sets(p) -> str:
    """What a profile changes besides budgets (recorded with every run it makes)."""
    parts = []
    if p.gamma is not None:
        parts.append(f"gamma {p.gamma:g}")
    if p.model_selection != "final":
        states = f"{p.validation_states} states, " if p.validation_states else ""
        rank = ", RMS first" if p.validation_rank != "duty_cycle" else ""
        parts.append(f"{p.model_selection} ({states}{p.validation_horizon_s:g} s{rank})")
    for key in ("eval_horizon_s", "max_episode_steps", "learning_starts", "buffer_size"):
        if getattr(p, key) is not None:
            parts.append(f"{key} {getattr(p, key):g}")
    return ", ".join(parts) or "the presets (Appendix A, SB3's defaults)"


@app.command("experiments")
def experiments_cmd() -> None:
    """List the experiments of experiments.toml (the paper's Table 1) and the profiles' budgets."""
    m = matrix()
    t = Table(title=f"Experiments ({m.path})", title_justify="left")
    t.add_column("exp", justify="right", no_wrap=True)
    t.add_column("perturbations")
    t.add_column("T (s)", justify="right", no_wrap=True)
    for name in m.profiles:
        t.add_column(name, justify="right", no_wrap=True)
    t.add_column("finished runs")
    counts = _existing_runs()
    for e in m.experiments:
        t.add_row(e.key, ", ".join(e.perturbations) or "-", f"{e.eval_horizon_s:g}",
                  *[_steps(p.budget(e.timesteps, e.key)) for p in m.profiles.values()],
                  _runs_cell(counts.get(e.key, {})))
    console.print(t)
    console.print("Profile columns: training steps per expert (and per GAIL learner).", highlight=False)
    pt = Table(title="Profiles", title_justify="left")
    pt.add_column("profile", no_wrap=True)
    pt.add_column("sets")
    pt.add_column("description")
    for p in m.profiles.values():
        pt.add_row(p.name, _profile_sets(p), p.description)
    console.print(pt)
