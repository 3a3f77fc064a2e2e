"""The paper's figures from the results database (matplotlib Agg; PNG and PDF side by side).

* :func:`trace_figure`: alpha(t) of one evaluation from the six initial states (the ``trace``
  artifact of the evaluation run, loaded through its database row, sha256-checked);
* :func:`group_figure`: one panel per experiment of a group (single failures 2-4, failure with
  misalignment 5-7, two failures 12-14, gyro errors 9-11, gyro drift levels 11:1e-2/1e-3/1e-4);
* :func:`curves_figure`: mean episode reward over timesteps, smoothed with a rolling mean: the
  learner's true (env) reward against the expert's (the paper's learner-vs-expert figure), or an
  ablation (SAC vs DDPG expert, GAIL-SAC vs GAIL-PPO, all vs fewer expert transitions).

Runs are chosen exactly as the tables choose them (:class:`capctl.report.tables.Catalog`).
Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.errors import CapctlError, UserError
from capctl.paper import FIGURE_GROUPS
from capctl.report import queries
from capctl.report.figures import _pyplot, plot_trace
from capctl.report.queries import RunRow
from capctl.report.tables import (
    EXPERT,
    LEARNER,
    PD,
    Catalog,
    Missing,
    NothingToReport,
    Role,
    resolve_profile,
    suggested_buffer,
)
from capctl.store import repo
from capctl.store.db import Store

__all__ = ["GROUPS", "CURVE_ABLATIONS", "Figure", "load_trace", "trace_figure", "group_figure", "curves_figure"]

GROUPS = FIGURE_GROUPS  # --exp-group name -> (experiments, the paper's figure caption): capctl.paper

ROLES = {"expert": EXPERT, "learner": LEARNER, "pd": PD}
EXPERT_REWARD = "train/episode_reward"
LEARNER_REWARD = "train/true_episode_reward"  # the learner's true env reward, not GAIL's

#: curves --ablation kind -> [(role, metric)]; "expert-buffer" adds the --expert-buffer runs found.
CURVE_ABLATIONS: dict[str | None, list[tuple[Role, str]]] = {
    None: [(Role("SAC expert", "expert"), EXPERT_REWARD), (Role("GAIL-SAC learner", "learner"), LEARNER_REWARD)],
    "algo": [(Role("SAC expert", "expert"), EXPERT_REWARD),
             (Role("DDPG expert", "expert", algo="ddpg"), EXPERT_REWARD)],
    "learner": [(Role("GAIL-SAC", "learner"), LEARNER_REWARD),
                (Role("GAIL-PPO", "learner", learner="ppo"), LEARNER_REWARD)],
    "expert-buffer": [(Role("all expert transitions", "learner"), LEARNER_REWARD)],
}


@dataclass
class Figure:
    """What a figure function wrote, and the runs it would have drawn but could not."""

    paths: list[Path]
    title: str
    missing: list[Missing] = field(default_factory=list)


def _cat(store: Store | Catalog, matrix: Matrix) -> Catalog:
    return store if isinstance(store, Catalog) else Catalog(store, matrix)


def load_trace(store: Store, eval_run_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(time_s, alpha_deg[state, t]) of an evaluation run, from its sha256-verified trace artifact."""
    art = queries.artifact_of(store, eval_run_id, "trace")
    if art is None:
        raise CapctlError(f"evaluation run {eval_run_id} has no recorded trace artifact")
    path = repo.verified_artifact_path(store, art)
    with np.load(path, allow_pickle=False) as z:
        return np.asarray(z["time_s"]), np.atleast_2d(np.asarray(z["alpha_deg"], dtype=float))


def _what(ev: RunRow) -> str:
    return f"run{ev.parent_run_id}" if ev.parent_run_id is not None else str(ev.config.get("controller") or "baseline")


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
                                       (f"capctl evaluate --run {run_id}",))])
    return ev


def trace_figure(store: Store | Catalog, matrix: Matrix, run_id: int, out_dir: str | Path) -> Figure:
    """alpha(t) from the six initial states of an evaluation (or of an expert / learner run's newest one)."""
    cat = _cat(store, matrix)
    ev = resolve_evaluation(cat, run_id)
    t, alpha = load_trace(cat.store, ev.id)
    what = _what(ev)
    title = (f"Experiment {ev.exp_key}: {ev.exp_description} ({what}, evaluation run {ev.id}, "
             f"T = {float(ev.config.get('horizon_s', t[-1])):g} s)")
    paths = plot_trace(t, alpha, Path(out_dir) / f"{ev.exp_label}_{what}_trace", title=title)
    return Figure(paths, title)


def _save(fig, stem: Path) -> list[Path]:
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for p in out:
        fig.savefig(p)
    return out


def _grid(n: int) -> tuple[int, int]:
    ncols = 1 if n == 1 else (2 if n in (2, 4) else 3)
    return math.ceil(n / ncols), ncols


def group_figure(store: Store | Catalog, matrix: Matrix, group: str, role: str = "expert",
                 profile: str | None = None, out_dir: str | Path = "results/figures",
                 threshold_deg: float = 10.0) -> Figure:
    """One alpha(t) panel per experiment of a group, for the expert, the learner or the PD controller."""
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
    short = f"Experiment: {caption}\n({label}, profile {prof})"
    if not panels:
        raise NothingToReport(f"nothing to plot for group {group} ({label}, profile {prof})", missing)
    plt = _pyplot()
    nrows, ncols = len(panels), 1  # stacked, as the paper's subfigures (a), (b), (c)
    fig, axes = plt.subplots(nrows, ncols, figsize=(8.0, 0.6 + 3.0 * nrows), dpi=110, squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (key, ev, t, alpha) in zip(axes.flat, panels):
        for i, a in enumerate(alpha):
            ax.plot(t, a, lw=0.9, label=f"initial state {i + 1}")
        ax.axhline(threshold_deg, color="red", lw=1.1, label=f"{threshold_deg:g} deg threshold")
        ax.set_xlim(t[0], t[-1])
        ax.set_ylim(0, max(180.0 if alpha.max() > 120 else 0, float(alpha.max()) * 1.05, threshold_deg * 2))
        ax.set_title(f"Experiment {key}: {ev.exp_description}\n({_what(ev)}, evaluation run {ev.id})", fontsize=8)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(r"$\alpha$ (deg)")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=6, ncol=4, loc="upper right")
    fig.suptitle(short, fontsize=10)
    fig.tight_layout()
    paths = _save(fig, Path(out_dir) / f"group_{group}_{role}_{prof}_trace")
    plt.close(fig)
    return Figure(paths, title, missing)


def _smooth(values: Sequence[float], window: int) -> np.ndarray:
    import pandas as pd

    return pd.Series(values, dtype=float).rolling(window, min_periods=1).mean().to_numpy()


def _buffer_roles(cat: Catalog, exp: str, profile: str) -> list[tuple[Role, str]]:
    ks = sorted({r.config.get("expert_buffer") for r in cat.runs
                 if r.kind == "learner" and r.exp_key == exp and r.profile == profile
                 and r.config.get("method") == "gail" and r.config.get("learner") == "sac"
                 and r.config.get("expert_buffer") is not None and r.config.get("expert_controller") is None})
    return [(Role(f"{k} expert transitions", "learner", expert_buffer=int(k)), LEARNER_REWARD) for k in ks]


def curves_figure(store: Store | Catalog, matrix: Matrix, exps: Sequence[str], profile: str | None = None,
                  ablation: str | None = None, window: int = 20, out_dir: str | Path = "results/figures") -> Figure:
    """Mean episode reward over timesteps (rolling mean over ``window`` episodes), one panel per experiment."""
    if ablation == "reward":
        raise UserError("reward-ablation curves would compare two different reward functions (each run's "
                        "training reward is its own); compare their evaluations: capctl report --ablation reward")
    if ablation not in CURVE_ABLATIONS:
        raise UserError(f"unknown curves ablation {ablation!r}; known: algo, learner, expert-buffer")
    if window < 1:
        raise UserError("--window must be >= 1")
    if not exps:
        raise UserError("give at least one experiment")
    cat = _cat(store, matrix)
    prof, how = resolve_profile(cat, profile)
    keys = [matrix.experiment(e).key for e in exps]
    panels, missing = [], []
    for key in keys:
        series = list(CURVE_ABLATIONS[ablation])
        if ablation == "expert-buffer":
            extra = _buffer_roles(cat, key, prof)
            series += extra
            if not extra:
                k = suggested_buffer(cat, key, prof)
                missing.append(Missing(key, "fewer expert transitions",
                                       f"no GAIL-SAC learner with --expert-buffer (profile {prof})",
                                       (f"capctl imitate --exp {key} --expert-buffer {k} --profile {prof}",)))
        lines = []
        for role, metric in series:
            runs = cat.finished_per_seed(role, key, prof)
            if not runs:
                missing.append(cat.missing_run(role, key, prof, cat.candidates(role, key, prof)))
                continue
            for run in runs:
                steps, vals = queries.metric_series(cat.store, run.id, metric)
                if not steps:
                    missing.append(Missing(key, role.label, f"run {run.id} recorded no {metric} points"))
                    continue
                lines.append((role.label, run, metric, np.asarray(steps), _smooth(vals, window)))
        if lines:
            panels.append((key, lines))
    what = {None: "learner vs expert", "algo": "SAC vs DDPG expert", "learner": "GAIL-SAC vs GAIL-PPO",
            "expert-buffer": "all vs fewer expert transitions"}[ablation]
    title = f"Mean episode reward during training: {what} (rolling mean of {window} episodes, {how})"
    short = f"Mean episode reward during training: {what}\n(rolling mean of {window} episodes, profile {prof})"
    if not panels:
        raise NothingToReport(f"no learning curves to plot for experiment(s) {', '.join(keys)} ({what}, "
                              f"profile {prof})", missing)
    plt = _pyplot()
    nrows, ncols = _grid(len(panels))
    fig, axes = plt.subplots(nrows, ncols, figsize=(6.0 * ncols, 4.6 * nrows), dpi=110, squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", ":", "-."]
    for ax, (key, lines) in zip(axes.flat, panels):
        labels = list(dict.fromkeys(lbl for lbl, *_ in lines))
        imitated = {run.config.get("expert_run") for _, run, *_ in lines if run.kind == "learner"}
        nth: dict[str, int] = {}
        for lbl, run, _metric, steps, smooth in lines:
            c = colors[labels.index(lbl) % len(colors)]
            k = nth[lbl] = nth.get(lbl, -1) + 1  # one colour per role, one line style per seed within it
            seed = f", seed {run.seed}" if run.seed is not None else ""
            src = f", imitates run {run.config['expert_run']}" if run.config.get("expert_run") is not None else ""
            ax.plot(steps, smooth, lw=2.2 if run.id in imitated else 1.2, color=c, ls=styles[k % len(styles)],
                    label=f"{lbl} (run {run.id}{seed}{src})" + (": imitated" if run.id in imitated else ""))
        ax.set_title(f"Experiment {key}: {cat.matrix.experiment(key).description}", fontsize=8)
        ax.set_xlabel("timesteps")
        ax.set_ylabel("mean episode reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)  # off the lines
    fig.suptitle(short, fontsize=9)
    fig.tight_layout()
    tag = (ablation or "learner-vs-expert")
    which = "all" if set(keys) == {e.key for e in matrix.experiments} else "_".join(_label(matrix, k) for k in keys)
    if len(which) > 60:
        which = f"{len(keys)}exps_{_label(matrix, keys[0])}-{_label(matrix, keys[-1])}"
    stem = f"curves_{tag}_{prof}_{which}"
    paths = _save(fig, Path(out_dir) / stem)
    plt.close(fig)
    return Figure(paths, title, missing)


def _label(matrix: Matrix, key: str) -> str:
    return matrix.experiment(key).label


#: what ``runs_figure`` draws by default: the paper's duty cycle per checkpoint and the training reward
RUN_METRICS = ("eval_300s/duty_cycle", "eval_300s/rms_deg", "train/episode_reward")


def runs_figure(store: Store, run_ids: Sequence[int], metrics: Sequence[str] = RUN_METRICS, window: int = 20,
                out_dir: str | Path = "results/figures", name: str | None = None) -> Figure:
    """One panel per metric over timesteps, one line per run, colored by trainer (SB3, lean, lockstep),
    or by run when they all share one trainer.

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
    trainers = list(dict.fromkeys(r.config.get("trainer", "sb3") for r in rows.values() if r.id in run_ids))
    order = [i for i in run_ids if i in rows]
    for ax, (metric, lines) in zip(axes.flat, panels):
        for run, steps, y in lines:
            tr = run.config.get("trainer", "sb3")
            k = trainers.index(tr) if len(trainers) > 1 else order.index(run.id)
            ax.plot(steps, y, lw=1.2, marker="o" if metric.startswith(("eval_", "val_")) else None, ms=3,
                    color=colors[k % len(colors)], label=f"{tr}, seed {run.seed} (run {run.id})")
        if metric.endswith("duty_cycle"):
            ax.axhline(0.9, color="red", lw=0.8, ls="--")
            ax.set_ylim(-0.02, 1.02)
        ax.set_title(metric, fontsize=9)
        ax.set_xlabel("timesteps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    first = rows[run_ids[0]]
    title = f"Experiment {first.exp_key}: runs {', '.join(map(str, run_ids))}"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    stem = name or f"runs_{first.exp_label}_{'-'.join(map(str, run_ids))}"
    paths = _save(fig, Path(out_dir) / stem)
    plt.close(fig)
    return Figure(paths, title, missing)
