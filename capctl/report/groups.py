"""Experiment-group figures: one alpha(t) panel per experiment of a group (single failures 2-4,
failure with misalignment 5-7, two failures 12-14, gyro errors 9-11, gyro drift levels
11:1e-2/1e-3/1e-4), for the expert, the learner or the PD controller.

Runs are chosen exactly as the tables choose them (:class:`capctl.report.tables.Catalog`).
Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.paper import FIGURE_GROUPS
from capctl.report.figbase import Figure, _cat, _save
from capctl.report.figures import _pyplot, draw_trace, wrap_title, zoom_window
from capctl.report.tables import EXPERT, LEARNER, PD, Catalog, NothingToReport, resolve_profile
from capctl.report.traces import _horizon, _who, load_trace
from capctl.store.db import Store

__all__ = ["GROUPS", "ROLES", "group_figure"]

GROUPS = FIGURE_GROUPS  # --exp-group name -> (experiments, the paper's figure caption): capctl.paper

ROLES = {"expert": EXPERT, "learner": LEARNER, "pd": PD}


def group_figure(store: Store | Catalog, matrix: Matrix, group: str, role: str = "expert",
                 profile: str | None = None, out_dir: str | Path = "results/figures",
                 threshold_deg: float = 10.0) -> Figure:
    """One alpha(t) panel per experiment of a group, for the expert, the learner or the PD controller
    (over a long T, each a transient and a hold panel)."""
    if group not in GROUPS:
        raise UserError(f"unknown experiment group {group!r}; known: {', '.join(GROUPS)}")
    if role not in ROLES:
        raise UserError(f"unknown role {role!r}; known: {', '.join(ROLES)}")
    cat = _cat(store, matrix)
    prof, how = resolve_profile(cat, profile)
    exps, caption = GROUPS[group]
    panels, missing = [], []
    for exp in exps:
        key = matrix.experiment(exp).key
        used, miss = cat.select(ROLES[role], key, prof)
        missing += miss
        if used:
            run, ev = used[0]  # the lowest seed
            panels.append((key, ev, *load_trace(cat.store, ev.id)))
    label = {"expert": "SAC expert", "learner": "GAIL-SAC learner", "pd": "PD controller"}[role]
    title = f"Experiment: {caption} ({label}, {how})"
    if not panels:
        raise NothingToReport(f"nothing to plot for group {group} ({label}, profile {prof})", missing)
    drawn = [key for key, *_ in panels]
    short = f"{caption}: {label}, profile {prof}"
    if len(drawn) < len(exps):
        short += f"\n(experiments {', '.join(drawn)} drawn; the others have no evaluated run yet)"
    plt = _pyplot()
    split = any(zoom_window(t) is not None for *_, t, _a in panels)
    nrows = len(panels)  # stacked, as the paper's subfigures (a), (b), (c)
    fig = plt.figure(figsize=(10.0 if split else 8.0, 1.2 + 3.1 * nrows), dpi=110, layout="constrained")
    subs = np.atleast_1d(fig.subfigures(nrows, 1))
    handles, texts = [], []
    for sub, (key, ev, t, alpha) in zip(subs, panels):
        _axes, handles, texts = draw_trace(sub, t, alpha, threshold_deg=threshold_deg)
        sub.suptitle(wrap_title(f"Experiment {key}: {ev.exp_description} ({_who(cat.by_id.get(ev.parent_run_id), ev)}, "
                                f"evaluation run {ev.id}, "
                                f"T = {_horizon(ev, t[-1]):g} s)", 110), fontsize=8)
    fig.legend(handles, texts, loc="outside lower center", ncol=min(len(texts), 7), fontsize=7, frameon=False)
    fig.suptitle(wrap_title(short, 100), fontsize=10)
    paths = _save(fig, Path(out_dir) / f"group_{group}_{role}_{prof}_trace")
    plt.close(fig)
    return Figure(paths, title, missing)
