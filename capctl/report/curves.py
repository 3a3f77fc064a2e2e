"""Learning-curve figures of the paper: mean episode reward over timesteps, smoothed with a rolling
mean: the learner's true (env) reward against the expert's (the paper's learner-vs-expert figure), or
an ablation (SAC vs DDPG expert, GAIL-SAC vs GAIL-PPO, all vs fewer expert transitions).

Runs are chosen exactly as the tables choose them (:class:`capctl.report.tables.Catalog`); chosen
runs compared by trainer: :mod:`capctl.report.run_curves`. Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.report.figbase import Figure, _band, _cat, _save, _smooth
from capctl.report.figures import _pyplot, wrap_title
from capctl.report.tables import Catalog, Missing, NothingToReport, Role, resolve_profile, suggested_buffer
from capctl.store import queries
from capctl.store.db import Store

__all__ = ["CURVE_ABLATIONS", "EXPERT_REWARD", "LEARNER_REWARD", "curves_figure"]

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



def _grid(n: int) -> tuple[int, int]:
    ncols = 1 if n == 1 else (2 if n in (2, 4) else 3)
    return math.ceil(n / ncols), ncols


def _buffer_roles(cat: Catalog, exp: str, profile: str) -> list[tuple[Role, str]]:
    ks = sorted({s.expert_buffer for r in cat.runs
                 if r.kind == "learner" and r.exp_key == exp and r.profile == profile
                 and (s := cat.spec(r)).method == "gail" and s.learner == "sac"
                 and s.expert_buffer is not None and s.expert_controller is None})
    return [(Role(f"{k} expert transitions", "learner", expert_buffer=int(k)), LEARNER_REWARD) for k in ks]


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
                runs = cat.stand_ins(role, key, prof)  # its training curve is the one a selecting learner has
                if not runs:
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

