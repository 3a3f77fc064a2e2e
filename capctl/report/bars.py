"""The tables at a glance: duty cycle and RMS per experiment as bars, the paper's values beside them.

One figure per set of rows: ``tables`` (the experiments of Tables 2-6, PD controller, SAC expert and
GAIL-SAC learner each) or one of the paper's ablations (``algo``, ``reward``, ``learner``,
``expert-buffer``). A bar is the mean over seeds of a row's runs, exactly the row the table prints
(the runs are chosen by :mod:`capctl.report.tables`, so the figure and the table never disagree);
each seed is a dot on its bar, so three seeds show their spread, and the paper's published value
is a black bar across (Tables 2-6 only: the appendices' ablations publish figures, not numbers). A
row with no run yet is a labelled gap, never a zero.

Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.errors import UserError
from capctl.paper import ABLATIONS, PAPER_TABLES
from capctl.report.figbase import Figure, _cat, _save
from capctl.report.figures import _pyplot, wrap_title
from capctl.report.tables import (
    Catalog,
    Missing,
    NothingToReport,
    ablation_roles,
    ablation_table,
    baseline_table,
    paper_values,
    resolve_profile,
)
from capctl.store.db import Store

__all__ = ["SETS", "BAR_METRICS", "Bar", "bar_data", "bars_figure"]

#: what a bars figure can show: the experiments of Tables 2-6, or one ablation
SETS = ("tables", *ABLATIONS)
#: the legend of a hatched bar (:attr:`Bar.stand_in`)
STAND_IN = "stand-in: final weights (its selecting learner not yet trained)"
#: the panels, top to bottom
BAR_METRICS = ("duty cycle", "RMS")
#: Tables 2-6's rows in the figure's words, and their paper.toml role
_TABLE_SERIES = {"PD": ("PD controller", None), "expert": ("SAC expert", "expert"),
                 "learner": ("GAIL-SAC learner", "learner")}
_PD_COLOR = "#7f7f7f"
_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#17becf")  # the others, in order


@dataclass(frozen=True)
class Bar:
    """One bar group member: a table row's per-seed values and the paper's value, per metric."""

    exp: str
    series: str
    values: dict[str, list[float]] = field(hash=False)  # metric -> one value per seed (its evaluation's mean)
    paper: dict[str, float] = field(hash=False, default_factory=dict)  # metric -> published (absent: none)
    evals: tuple[int, ...] = ()
    #: a learner trained before its profile selected the learners' weights, standing in for the row's
    #: missing run (``*`` in the table, :meth:`capctl.report.catalog.Catalog.stand_ins`): drawn hatched
    stand_in: bool = False

    def mean(self, metric: str) -> float:
        v = self.values[metric]
        return sum(v) / len(v)


@dataclass
class BarData:
    """What a bars figure draws: experiments (x groups), series (bars in a group), the bars present."""

    exps: list[str]
    series: list[str]
    bars: dict[tuple[str, str], Bar]
    missing: list[Missing]
    title: str  # with how the profile was chosen (the report's index)
    heading: str  # what the figure shows (its own title)
    profile: str


def _table_of(exp: str) -> int:
    return next(n for n, keys in PAPER_TABLES.items() if exp in keys)


def bar_data(store: Store | Catalog, matrix: Matrix, of: str = "tables", profile: str | None = None) -> BarData:
    """The bars of ``of`` (one of :data:`SETS`), taken from the table of the same rows."""
    if of not in SETS:
        raise UserError(f"unknown bars set {of!r}; known: {', '.join(SETS)}")
    cat = _cat(store, matrix)
    prof, how = resolve_profile(cat, profile)
    if of == "tables":
        exps = [matrix.experiment(k).key for n in sorted(PAPER_TABLES) for k in PAPER_TABLES[n]]
        df = baseline_table(cat, matrix, profile=prof, exps=exps)
        series = [name for name, _ in _TABLE_SERIES.values()]
        rename = {row: name for row, (name, _) in _TABLE_SERIES.items()}
        pv = paper_values()["rows"]
        heading = "Tables 2-6 at a glance: PD controller, SAC expert and GAIL-SAC learner per experiment"
    else:
        df = ablation_table(cat, matrix, of, profile=prof)
        exps = [matrix.experiment(k).key for k in ABLATIONS[of].experiments]
        series = [r.label for r in ablation_roles(of)]
        rename, pv = {}, {}
        heading = f"Ablation {of}: {ABLATIONS[of].what} ({ABLATIONS[of].where})"
    missing = list(df.attrs.get("missing", []))
    for label in [*df["row"], *(mi.row for mi in missing if mi.exp in exps)]:
        label = rename.get(label, label)
        if label not in series:
            series.append(label)
    bars: dict[tuple[str, str], Bar] = {}
    for rec in df.to_dict("records"):
        exp, row = str(rec["exp"]), str(rec["row"])
        evals = tuple(int(x) for x in str(rec["evals"]).split())
        values = {m: [float(cat.means[e].means[m]) for e in evals] for m in BAR_METRICS}
        paper: dict[str, float] = {}
        if of == "tables" and (role := _TABLE_SERIES[row][1]) is not None:
            pub = pv.get((_table_of(exp), exp, role), {})
            paper = {m: float(pub[m]) for m in BAR_METRICS if m in pub}
        name = rename.get(row, row)
        bars[(exp, name)] = Bar(exp, name, values, paper, evals, stand_in="*" in str(rec["runs"]))
    if not bars:
        raise NothingToReport(f"no bar to draw for {of} (profile {prof}): none of its rows has a run", missing)
    return BarData(exps, series, bars, missing, f"{heading}, {how}", heading, prof)


def bars_figure(store: Store | Catalog, matrix: Matrix, of: str = "tables", profile: str | None = None,
                out_dir: str | Path = "results/figures", metrics: Sequence[str] = BAR_METRICS) -> Figure:
    """Bars of ``of`` (``tables`` or an ablation), one panel per metric; PNG and PDF."""
    data = bar_data(store, matrix, of, profile)
    plt = _pyplot()
    n_series = len(data.series)
    group = min(0.8, 0.28 * n_series)  # an experiment's bars together; a bar no wider than in a full group
    width = group / n_series
    x = np.arange(len(data.exps), dtype=float)
    fig_w = max(6.0, 1.0 + 0.95 * len(data.exps) * max(1, n_series / 3))
    fig, axes = plt.subplots(len(metrics), 1, figsize=(fig_w, 1.6 + 2.6 * len(metrics)),
                             dpi=110, layout="constrained", sharex=True, squeeze=False)
    others = iter(_COLORS * (1 + n_series // len(_COLORS)))
    colors = [_PD_COLOR if name == "PD controller" else next(others) for name in data.series]
    paper_drawn = seeds_drawn = stand_drawn = False
    for ax, metric in zip(axes[:, 0], metrics):
        top = 1.0 if metric == "duty cycle" else 0.0
        for j, name in enumerate(data.series):
            at = x - group / 2 + width * (j + 0.5)
            heights = [data.bars[(e, name)].mean(metric) if (e, name) in data.bars else math.nan for e in data.exps]
            color = colors[j]
            # an edge of the bar's own colour: a zero (PD in the misaligned 5-8) shows as a line, not a gap
            ax.bar(at, np.nan_to_num(heights, nan=0.0), width * 0.92, color=color, edgecolor=color, lw=0.8,
                   label=name, zorder=2)
            for xi, e in zip(at, data.exps):
                b = data.bars.get((e, name))
                if b is None:
                    ax.text(xi, 0.0, " not run", rotation=90, ha="center", va="bottom", fontsize=6.5,
                            color="#555555", zorder=3)
                    continue
                vals = b.values[metric]
                top = max(top, *vals, b.paper.get(metric, 0.0))
                if b.stand_in:  # hatched over its colour: the row's run is still missing
                    ax.bar(xi, b.mean(metric), width * 0.92, color="white", edgecolor=color, hatch="////", lw=0.8,
                           zorder=2.5, label=STAND_IN if not stand_drawn else None)
                    stand_drawn = True
                if metric == "duty cycle":  # the headline number, in a row above every bar, dot and paper's value
                    ax.text(xi, 1.015, f"{b.mean(metric):.2f}", rotation=90, ha="center",
                            va="bottom", fontsize=6, zorder=3)
                if len(vals) > 1:
                    ax.plot([xi] * len(vals), vals, "o", ms=3.2, mfc="white", mec="black", mew=0.7, zorder=4,
                            label="each seed" if not seeds_drawn else None)
                    seeds_drawn = True
                if metric in b.paper:
                    ax.plot([xi - width * 0.5, xi + width * 0.5], [b.paper[metric]] * 2, color="black", lw=2.2,
                            zorder=5, solid_capstyle="butt", label="paper" if not paper_drawn else None)
                    paper_drawn = True
        ax.set_ylabel("duty cycle (within 10 deg)" if metric == "duty cycle" else f"{metric} (deg)", fontsize=8)
        if metric == "duty cycle":
            ax.set_ylim(0.0, 1.2)
            ax.set_yticks(np.linspace(0.0, 1.0, 6))
        else:
            ax.set_ylim(0.0, top * 1.08 if top > 0 else 1.0)
        ax.grid(axis="y", lw=0.4, alpha=0.5, zorder=0)
        ax.tick_params(labelsize=7.5)
    labels = [f"exp {e}" + (f"\n(Table {_table_of(e)})" if of == "tables" else "") for e in data.exps]
    axes[-1, 0].set_xticks(x, labels)
    axes[-1, 0].set_xlim(-0.6, len(data.exps) - 0.4)  # one experiment's bars keep their width
    found: dict[str, object] = {}
    for ax in axes[:, 0]:
        for h, t in zip(*ax.get_legend_handles_labels()):
            found.setdefault(t, h)
    texts = [t for t in [*data.series, STAND_IN, "each seed", "paper"] if t in found]
    handles = [found[t] for t in texts]
    fig.legend(handles, texts, loc="outside lower center", ncol=min(len(texts), 6), fontsize=7.5, frameon=False)
    n_seeds = sorted({len(b.evals) for b in data.bars.values()})
    seeds = f"{n_seeds[0]}" if len(n_seeds) == 1 else f"{n_seeds[0]}-{n_seeds[-1]}"
    short = (f"{data.heading}, profile {data.profile}\n"
             f"bar: mean over seeds ({seeds} per row) of the mean over the six initial states"
             + ("; dot: each seed" if seeds_drawn else "") + ("; black: the paper's value" if paper_drawn else ""))
    fig.suptitle(wrap_title(short, int(fig_w * 11.5)), fontsize=9)  # ~11.5 characters an inch at 9 pt
    paths = _save(fig, Path(out_dir) / f"bars_{of}_{data.profile}")
    plt.close(fig)
    return Figure(paths, data.title, data.missing)
