"""Curves of chosen runs: one panel per metric over timesteps, one line per run, colored by trainer
(SB3, lean, lockstep): runs of one config trained differently, or seeds of one setting
(:func:`runs_figure`, ``capctl plot runs``). Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from capctl.errors import UserError
from capctl.report.figbase import Figure, _band, _save, _smooth
from capctl.report.figures import _pyplot
from capctl.report.tables import Missing, NothingToReport
from capctl.runs import ExpertSpec, LearnerSpec, spec_of
from capctl.store import queries
from capctl.store.db import Store
from capctl.store.queries import RunRow

__all__ = ["RUN_METRICS", "runs_figure"]

#: what ``runs_figure`` draws by default: the paper's duty cycle per checkpoint and the training reward
RUN_METRICS = ("eval_300s/duty_cycle", "eval_300s/rms_deg", "train/episode_reward")


def _trainer(run: RunRow) -> str:
    """The trainer of an expert or learner run (``sb3``, ``lean``, ``lockstep``); ``sb3`` for other kinds."""
    s = spec_of(run.kind, run.config)
    return s.trainer if isinstance(s, (ExpertSpec, LearnerSpec)) else "sb3"



def runs_figure(store: Store, run_ids: Sequence[int], metrics: Sequence[str] = RUN_METRICS, window: int = 20,
                out_dir: str | Path = "results/figures", name: str | None = None, band: bool = False) -> Figure:
    """One panel per metric over timesteps, one line per run, colored by trainer (SB3, lean, lockstep),
    or by run when they all share one trainer. ``band``: the runs of each trainer as their mean and a
    +-1 sample std band (one group when they all share one trainer).

    For comparing runs of one config trained differently (issue 7's learning-quality check) or
    seeds of one setting; ``eval_<H>s/*`` points come from ``capctl evaluate --run ID --checkpoints``.
    Training curves (``train/*``) are smoothed with a rolling mean over ``window`` episodes.
    """
    if not run_ids:
        raise UserError("give at least one run id")
    if window < 1:
        raise UserError("--window must be >= 1")
    rows = {r.id: r for r in queries.runs(store)}
    bad = [i for i in run_ids if i not in rows]
    if bad:
        raise UserError(f"no run with id {', '.join(map(str, bad))}")
    panels = []
    missing: list[Missing] = []
    for metric in metrics:
        lines = []
        for rid in run_ids:
            steps, vals = queries.metric_series(store, rid, metric)
            if not steps:
                horizon = metric.split("/")[0][len("eval_"):].rstrip("s")
                missing.append(Missing(rows[rid].exp_key, f"run {rid}", f"no {metric} points",
                                       (f"capctl evaluate --run {rid} --checkpoints --horizon {horizon}",)
                                       if metric.startswith("eval_") else ()))
                continue
            y = _smooth(vals, window) if metric.startswith("train/") else np.asarray(vals)
            lines.append((rows[rid], np.asarray(steps), y))
        if lines:
            panels.append((metric, lines))
    if not panels:
        raise NothingToReport(f"runs {', '.join(map(str, run_ids))} recorded none of {', '.join(metrics)}", missing)
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.8), dpi=110, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    trainers = list(dict.fromkeys(_trainer(r) for r in rows.values() if r.id in run_ids))
    order = [i for i in run_ids if i in rows]
    for ax, (metric, lines) in zip(axes.flat, panels):
        marker = "o" if metric.startswith(("eval_", "val_")) else None
        if band:
            for k, tr in enumerate(trainers):
                mine = [(run, steps, y) for run, steps, y in lines if _trainer(run) == tr]
                if not mine:
                    continue
                c = colors[k % len(colors)]
                ids = ", ".join(str(run.id) for run, *_ in mine)
                if len(mine) == 1:
                    run, steps, y = mine[0]
                    ax.plot(steps, y, lw=1.2, marker=marker, ms=3, color=c,
                            label=f"{tr}, seed {run.seed} (run {run.id})")
                    continue
                grid, mu, sd = _band([(steps, y) for _, steps, y in mine])
                ax.fill_between(grid, mu - sd, mu + sd, color=c, alpha=0.2, lw=0)
                ax.plot(grid, mu, lw=1.6, color=c, label=f"{tr}: mean of {len(mine)} runs ({ids})")
        for run, steps, y in ([] if band else lines):
            tr = _trainer(run)
            k = trainers.index(tr) if len(trainers) > 1 else order.index(run.id)
            ax.plot(steps, y, lw=1.2, marker=marker, ms=3,
                    color=colors[k % len(colors)], label=f"{tr}, seed {run.seed} (run {run.id})")
        if metric.endswith("duty_cycle"):
            ax.axhline(0.9, color="red", lw=0.8, ls="--")
            ax.set_ylim(-0.02, 1.02)
        ax.set_title(metric, fontsize=9)
        ax.set_xlabel("timesteps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    first = rows[run_ids[0]]
    title = f"Experiment {first.exp_key}: runs {', '.join(map(str, run_ids))}" + (
        " (mean and ±1 std band per trainer)" if band else "")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    stem = name or f"runs_{first.exp_label}_{'-'.join(map(str, run_ids))}" + ("_band" if band else "")
    paths = _save(fig, Path(out_dir) / stem)
    plt.close(fig)
    return Figure(paths, title, missing)
