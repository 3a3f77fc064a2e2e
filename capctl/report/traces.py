"""Trace figures: alpha(t) of one evaluation from the six initial states (the ``trace`` artifact of the
evaluation run, loaded through its database row, sha256-checked: :func:`load_trace`, the one trace
loader), chosen through the catalog (:func:`trace_figure`) or from the run's row alone, as every
evaluation writes it (:func:`evaluation_figure`). Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.errors import CapctlError, UserError
from capctl.report.figbase import Figure, _cat
from capctl.report.figures import plot_trace
from capctl.report.tables import EXPERT, LEARNER, Catalog, Missing, NothingToReport
from capctl.runs import ExpertSpec, LearnerSpec, spec_of
from capctl.store import queries, repo
from capctl.store.db import Store
from capctl.store.queries import RunRow

__all__ = ["load_trace", "resolve_evaluation", "trace_figure", "evaluation_figure", "write_evaluation_figure",
           "trace_stem"]


def load_trace(store: Store, eval_run_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(time_s, alpha_deg[state, t]) of an evaluation run, from its sha256-verified trace artifact."""
    art = queries.artifact_of(store, eval_run_id, "trace")
    if art is None:
        raise CapctlError(f"evaluation run {eval_run_id} has no recorded trace artifact")
    path = repo.verified_artifact_path(store, art)
    with np.load(path, allow_pickle=False) as z:
        return np.asarray(z["time_s"]), np.atleast_2d(np.asarray(z["alpha_deg"], dtype=float))


def _what(ev: RunRow) -> str:
    """The file-name label of what an evaluation evaluated: ``run7``, ``run7at300000``, ``pd``
    (the pipeline's own label of the evaluation)."""
    s = spec_of(ev.kind, ev.config)
    if ev.parent_run_id is None:
        return str(s.controller or "baseline")
    step = s.policy_step
    return f"run{ev.parent_run_id}" + ("" if step is None else f"at{int(step)}")


def _who(parent: RunRow | None, ev: RunRow) -> str:
    """What an evaluation evaluated, in words: ``SAC expert run 3``, ``GAIL-SAC learner run 5``, ``PD controller``."""
    s = spec_of(ev.kind, ev.config)
    if ev.parent_run_id is None:
        return f"{str(s.controller or 'baseline').upper()} controller"
    step = s.policy_step
    at = "" if step is None else f" at step {int(step):,}"
    if parent is None:
        return f"run {ev.parent_run_id}{at}"
    p = spec_of(parent.kind, parent.config)
    if isinstance(p, ExpertSpec):
        return f"{p.algo.kind.upper()} expert run {parent.id}{at}"
    if isinstance(p, LearnerSpec):
        what = f"GAIL-{str(p.learner or 'sac').upper()}" if p.method == "gail" else p.method.upper()
        return f"{what} learner run {parent.id}{at}"
    return f"{parent.kind} run {parent.id}{at}"


def _trace_title(ev: RunRow, parent: RunRow | None, t_end: float) -> str:
    return (f"Experiment {ev.exp_key}: {ev.exp_description}\n{_who(parent, ev)}, evaluation run {ev.id}, "
            f"T = {_horizon(ev, t_end):g} s")


def _horizon(ev: RunRow, default: float) -> float:
    """The horizon T an evaluation recorded (``default``, the trace's end, where it recorded none)."""
    h = spec_of(ev.kind, ev.config).horizon_s
    return float(default if h is None else h)


def resolve_evaluation(cat: Catalog, run_id: int) -> RunRow:
    """An evaluation run itself, or the newest finished evaluation (at its T) of an expert or learner run."""
    run = cat.by_id.get(run_id)
    if run is None:
        raise UserError(f"run {run_id} is not in {cat.store.url}")
    if run.kind == "evaluation":
        if run.status != "finished":
            raise UserError(f"evaluation run {run_id} is {run.status}, not finished")
        return run
    if run.kind not in ("expert", "learner"):
        raise UserError(f"run {run_id} is a {run.kind} run: give an evaluation, expert or learner run")
    ev = cat.evaluation_at_t(run)
    if ev is None:
        t = cat.run_horizon(run)
        raise NothingToReport(f"{run.kind} run {run_id} has no finished evaluation to plot",
                              [Missing(run.exp_key, f"{run.kind} run {run_id}",
                                       "no finished evaluation" + (f" at its T = {t:g} s" if t else ""),
                                       (cat.evaluate_command(run, run.profile) if run.profile
                                        else f"capctl evaluate --run {run_id}",), EXPERT if run.kind == "expert"
                                       else LEARNER)])
    return ev


def trace_figure(store: Store | Catalog, matrix: Matrix, run_id: int, out_dir: str | Path) -> Figure:
    """alpha(t) from the six initial states of an evaluation (or of an expert / learner run's newest one)."""
    cat = _cat(store, matrix)
    ev = resolve_evaluation(cat, run_id)
    t, alpha = load_trace(cat.store, ev.id)
    title = _trace_title(ev, cat.by_id.get(ev.parent_run_id), float(t[-1]))
    paths = plot_trace(t, alpha, trace_stem(out_dir, ev.exp_label, _what(ev)), title=title)
    return Figure(paths, title.replace("\n", ": ", 1))


def trace_stem(out_dir: str | Path, exp_label: str, what: str) -> Path:
    """Where an evaluation's trace figure goes: ``<out_dir>/<exp label>_<what>_trace`` (.png, .pdf)."""
    return Path(out_dir) / f"{exp_label}_{what}_trace"


def evaluation_figure(store: Store, eval_run_id: int, out_dir: str | Path | None = None) -> Figure:
    """The trace figure of one evaluation run, from its database row and trace artifact alone (no
    catalog of the whole database): what every evaluation writes, queued or not, under
    ``<results>/figures`` by default."""
    ev = repo.get_run(store, eval_run_id)
    if ev.kind != "evaluation":
        raise UserError(f"run {eval_run_id} is a {ev.kind} run, not an evaluation")
    parent = repo.get_run(store, ev.parent_run_id) if ev.parent_run_id is not None else None
    t, alpha = load_trace(store, ev.id)
    title = _trace_title(ev, parent, float(t[-1]))
    out = Path(out_dir) if out_dir is not None else Path(store.results_dir) / "figures"
    paths = plot_trace(t, alpha, trace_stem(out, ev.exp_label, _what(ev)), title=title)
    return Figure(paths, title.replace("\n", ": ", 1))


def write_evaluation_figure(store: Store, eval_run_id: int) -> list[Path] | None:
    """:func:`evaluation_figure` for the pipeline: a figure that cannot be drawn is a note on stderr,
    never a failed evaluation (its results are stored already). Returns the paths, or None."""
    try:
        return evaluation_figure(store, eval_run_id).paths
    except Exception as exc:  # noqa: BLE001 (matplotlib, a full disk, ...: the evaluation stands)
        import sys

        print(f"capctl: no trace figure for evaluation run {eval_run_id}: {exc}", file=sys.stderr)
        return None

