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
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.errors import CapctlError, UserError
from capctl.paper import FIGURE_GROUPS
from capctl.report.figures import _pyplot, draw_trace, plot_trace, save, wrap_title, zoom_window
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
from capctl.runs import ExpertSpec, LearnerSpec, spec_of
from capctl.store import queries, repo
from capctl.store.db import Store
from capctl.store.queries import RunRow

__all__ = ["GROUPS", "CURVE_ABLATIONS", "Figure", "load_trace", "trace_figure", "evaluation_figure",
           "write_evaluation_figure", "trace_stem", "group_figure", "curves_figure", "runs_figure"]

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


def _trainer(run: RunRow) -> str:
    """The trainer of an expert or learner run (``sb3``, ``lean``, ``lockstep``); ``sb3`` for other kinds."""
    s = spec_of(run.kind, run.config)
    return s.trainer if isinstance(s, (ExpertSpec, LearnerSpec)) else "sb3"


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


def _run_row(run) -> RunRow:
    """A RunRow of an ORM run (as repo.get_run returns it)."""
    e = run.experiment
    return RunRow(id=run.id, kind=run.kind, status=run.status, exp_key=e.key, exp_number=e.number,
                  exp_variant=e.variant, exp_description=e.description, parent_run_id=run.parent_run_id,
                  profile=run.profile, seed=run.seed, algo=run.algo, reward=run.reward, started_at=run.started_at,
                  timesteps_done=int(run.timesteps_done or 0), config=dict(run.config or {}))


def evaluation_figure(store: Store, eval_run_id: int, out_dir: str | Path | None = None) -> Figure:
    """The trace figure of one evaluation run, from its database row and trace artifact alone (no
    catalog of the whole database): what every evaluation writes, queued or not, under
    ``<results>/figures`` by default."""
    ev = _run_row(repo.get_run(store, eval_run_id))
    if ev.kind != "evaluation":
        raise UserError(f"run {eval_run_id} is a {ev.kind} run, not an evaluation")
    parent = _run_row(repo.get_run(store, ev.parent_run_id)) if ev.parent_run_id is not None else None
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


def _save(fig, stem: Path) -> list[Path]:
    return save(fig, stem)


def _grid(n: int) -> tuple[int, int]:
    ncols = 1 if n == 1 else (2 if n in (2, 4) else 3)
    return math.ceil(n / ncols), ncols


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


def _smooth(values: Sequence[float], window: int) -> np.ndarray:
    import pandas as pd

    return pd.Series(values, dtype=float).rolling(window, min_periods=1).mean().to_numpy()


def _buffer_roles(cat: Catalog, exp: str, profile: str) -> list[tuple[Role, str]]:
    ks = sorted({s.expert_buffer for r in cat.runs
                 if r.kind == "learner" and r.exp_key == exp and r.profile == profile
                 and (s := cat.spec(r)).method == "gail" and s.learner == "sac"
                 and s.expert_buffer is not None and s.expert_controller is None})
    return [(Role(f"{k} expert transitions", "learner", expert_buffer=int(k)), LEARNER_REWARD) for k in ks]


def _band(lines: list[tuple[np.ndarray, np.ndarray]], n: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, sample std) of several curves on a common grid over the steps they all cover."""
    lo = max(float(s[0]) for s, _ in lines)
    hi = min(float(s[-1]) for s, _ in lines)
    if hi <= lo:  # no common span: the union, each curve held at its ends
        lo, hi = min(float(s[0]) for s, _ in lines), max(float(s[-1]) for s, _ in lines)
    grid = np.linspace(lo, hi, n) if hi > lo else np.array([lo])
    ys = np.stack([np.interp(grid, s.astype(float), y) for s, y in lines])
    return grid, ys.mean(axis=0), (ys.std(axis=0, ddof=1) if len(ys) > 1 else np.zeros_like(grid))


def _series_names(labels: Sequence[str]) -> str:
    return labels[0] if len(labels) == 1 else ", ".join(labels[:-1]) + " vs " + labels[-1]


def curves_figure(store: Store | Catalog, matrix: Matrix, exps: Sequence[str], profile: str | None = None,
                  ablation: str | None = None, window: int = 20, out_dir: str | Path = "results/figures",
                  band: bool = False) -> Figure:
    """Mean episode reward over timesteps (rolling mean over ``window`` episodes), one panel per
    experiment that has a curve; the title names what is drawn (and what the comparison lacks).

    ``band``: the seeds of one series as their mean and a +-1 sample std band instead of a line each.
    """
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
    wanted: list[str] = []
    for key in keys:
        series = list(CURVE_ABLATIONS[ablation])
        if ablation == "expert-buffer":
            extra = _buffer_roles(cat, key, prof)
            series += extra
            if not extra:
                k = suggested_buffer(cat, key, prof)
                role = Role(f"{k} expert transitions", "learner", expert_buffer=k)
                missing.append(Missing(key, "fewer expert transitions",
                                       f"no GAIL-SAC learner with --expert-buffer (profile {prof})",
                                       (f"capctl imitate --exp {key} --expert-buffer {k} --profile {prof}",), role))
                wanted.append("fewer expert transitions")
        lines = []
        for role, metric in series:
            wanted.append(role.label)
            runs = cat.finished_per_seed(role, key, prof)
            if not runs:
                missing.append(replace(cat.missing_run(role, key, prof, cat.candidates(role, key, prof)), role=role))
                continue
            for run in runs:
                steps, vals = queries.metric_series(cat.store, run.id, metric)
                if not steps:
                    missing.append(Missing(key, role.label, f"run {run.id} recorded no {metric} points", (), role))
                    continue
                lines.append((role.label, run, metric, np.asarray(steps), _smooth(vals, window)))
        if lines:
            panels.append((key, lines))
    wanted = list(dict.fromkeys(wanted))
    if not panels:
        what = {None: "learner vs expert", "algo": "SAC vs DDPG expert", "learner": "GAIL-SAC vs GAIL-PPO",
                "expert-buffer": "all vs fewer expert transitions"}[ablation]
        raise NothingToReport(f"no learning curves to plot for experiment(s) {', '.join(keys)} ({what}, "
                              f"profile {prof})", missing)
    drawn = list(dict.fromkeys(lbl for _, lines in panels for lbl, *_ in lines))
    lacking = [w for w in wanted if w not in drawn]
    drawn_keys = [key for key, _ in panels]
    what = _series_names(drawn) + (f" ({_series_names(lacking)}: no curve yet)" if lacking else "")
    where = (f"experiment {drawn_keys[0]}" if len(drawn_keys) == 1 else f"experiments {', '.join(drawn_keys)}")
    if len(drawn_keys) < len(keys):
        where += f" ({len(keys) - len(drawn_keys)} of the {len(keys)} asked for have no curve yet)"
    seeds = "mean and ±1 std band over seeds, " if band and any(
        len([1 for lbl, *_ in lines if lbl == d]) > 1 for _, lines in panels for d in drawn) else ""
    title = f"Mean episode reward during training: {what}; {where} ({seeds}rolling mean of {window} episodes, {how})"
    short = (f"Mean episode reward during training: {what}\n{where}; {seeds}rolling mean of {window} episodes, "
             f"profile {prof}")
    plt = _pyplot()
    nrows, ncols = _grid(len(panels))
    fig, axes = plt.subplots(nrows, ncols, figsize=(6.0 * ncols, 4.6 * nrows), dpi=110, squeeze=False,
                             layout="constrained")
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", ":", "-."]
    for ax, (key, lines) in zip(axes.flat, panels):
        imitated = {cat.spec(run).expert_run for _, run, *_ in lines if run.kind == "learner"}
        groups = list(dict.fromkeys(lbl for lbl, *_ in lines))
        for lbl in groups:
            mine = [x for x in lines if x[0] == lbl]
            c = colors[drawn.index(lbl) % len(colors)]  # one colour per series across panels
            if band and len(mine) > 1:
                grid, mu, sd = _band([(steps, smooth) for *_, steps, smooth in mine])
                ids = ", ".join(str(run.id) for _, run, *_ in mine)
                ax.fill_between(grid, mu - sd, mu + sd, color=c, alpha=0.2, lw=0)
                ax.plot(grid, mu, lw=1.8, color=c, label=f"{lbl}: mean of {len(mine)} seeds (runs {ids})")
                continue
            for k, (_lbl, run, _metric, steps, smooth) in enumerate(mine):
                seed = f", seed {run.seed}" if run.seed is not None else ""
                ex = cat.spec(run).expert_run if run.kind == "learner" else None
                src = f", imitates run {ex}" if ex is not None else ""
                ax.plot(steps, smooth, lw=2.2 if run.id in imitated else 1.2, color=c, ls=styles[k % len(styles)],
                        label=f"{lbl} (run {run.id}{seed}{src})" + (": imitated" if run.id in imitated else ""))
        ax.set_title(wrap_title(f"Experiment {key}: {cat.matrix.experiment(key).description}"
                                + (f"\n{_series_names(groups)}" if len(panels) > 1 else ""), 70), fontsize=8)
        ax.set_xlabel("timesteps")
        ax.set_ylabel("mean episode reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)  # off the lines
    fig.suptitle(wrap_title(short, 70 * ncols), fontsize=9)
    tag = (ablation or "learner-vs-expert")
    which = ("all" if set(drawn_keys) == {e.key for e in matrix.experiments}
             else "_".join(_label(matrix, k) for k in drawn_keys))
    if len(which) > 60:
        which = f"{len(drawn_keys)}exps_{_label(matrix, drawn_keys[0])}-{_label(matrix, drawn_keys[-1])}"
    stem = f"curves_{tag}_{prof}_{which}" + ("_band" if seeds else "")
    paths = _save(fig, Path(out_dir) / stem)
    plt.close(fig)
    return Figure(paths, title, missing)


def _label(matrix: Matrix, key: str) -> str:
    return matrix.experiment(key).label


#: what ``runs_figure`` draws by default: the paper's duty cycle per checkpoint and the training reward
RUN_METRICS = ("eval_300s/duty_cycle", "eval_300s/rms_deg", "train/episode_reward")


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
