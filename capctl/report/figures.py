"""Figures in the paper's style (matplotlib, PNG and PDF). Imports neither torch nor MuJoCo.

The alpha(t) trace (:func:`plot_trace`, and :func:`draw_trace` for a panel of a larger figure)
shows the transient and the hold both: over a long horizon T (more than :data:`SPLIT_ABOVE_S`)
a first panel draws the first :func:`zoom_window` seconds at the full angle range and a second
one the rest of T, its angle axis scaled to what the states do there (the hold). The threshold
line is red and dashed, a colour no initial state is drawn in (:data:`STATE_COLORS` leaves out
red, orange, pink and grey); the legend sits below the data, the title above, wrapped to fit.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["plot_trace", "trace_figure", "draw_trace", "zoom_window", "save", "wrap_title", "STATE_COLORS",
           "THRESHOLD_COLOR", "SPLIT_ABOVE_S"]

#: one colour per initial state; none is red or near it, so the threshold line is never mistaken for a state
STATE_COLORS = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#17becf", "#000000", "#bcbd22", "#7f7fff")
THRESHOLD_COLOR = "#d62728"  # the paper's red line at alpha_max
#: a trace longer than this gets a transient panel and a hold panel
SPLIT_ABOVE_S = 600.0


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def zoom_window(time_s: np.ndarray) -> float | None:
    """Seconds the transient panel shows (300 s of a 2500 s trace), or None: one panel is enough."""
    span = float(time_s[-1] - time_s[0]) if len(time_s) else 0.0
    if span <= SPLIT_ABOVE_S:
        return None
    return float(min(300.0, span / 4.0))


def wrap_title(text: str, width: int = 90) -> str:
    """A title broken into lines of at most ``width`` characters (a figure's title is never cut)."""
    return "\n".join(textwrap.fill(part, width) for part in text.split("\n"))


def _ylim_top(alpha: np.ndarray, threshold_deg: float, headroom: float = 1.05) -> float:
    top = float(np.nanmax(alpha)) if alpha.size else 0.0
    return max(180.0 if top > 120 else 0.0, top * headroom, threshold_deg * 2)


def draw_trace(container, time_s: np.ndarray, alpha_deg: np.ndarray, *, threshold_deg: float = 10.0,
               labels: Sequence[str] | None = None, zoom_s: float | None = -1.0, panel_titles: bool = True):
    """Draw alpha(t) into ``container`` (a figure or subfigure); returns (axes, legend handles, labels).

    ``zoom_s``: the transient panel's length (default: :func:`zoom_window`); None: one panel of all T.
    """
    alpha = np.atleast_2d(np.asarray(alpha_deg, dtype=float))
    t = np.asarray(time_s, dtype=float)
    if zoom_s is not None and zoom_s < 0:
        zoom_s = zoom_window(t)
    names = list(labels) if labels else [f"initial state {i + 1}" for i in range(len(alpha))]
    if zoom_s is None:
        axes = [container.subplots(1, 1)]
        spans = [(t[0], t[-1])]
    else:
        axes = list(container.subplots(1, 2, gridspec_kw={"width_ratios": [1, 2]}))
        spans = [(t[0], t[0] + zoom_s), (t[0] + zoom_s, t[-1])]
    for k, (ax, (lo, hi)) in enumerate(zip(axes, spans)):
        sel = (t >= lo) & (t <= hi)
        for i, a in enumerate(alpha):
            ax.plot(t[sel], a[sel], lw=1.0, color=STATE_COLORS[i % len(STATE_COLORS)], label=names[i])
        ax.axhline(threshold_deg, color=THRESHOLD_COLOR, lw=1.3, ls="--",
                   label=rf"$\alpha_{{max}}$ = {threshold_deg:g} deg")
        ax.set_xlim(lo, hi)
        if k == 0:  # the transient (or the whole trace): the full angle range
            ax.set_ylim(0, _ylim_top(alpha, threshold_deg))
            ax.set_ylabel(r"$\alpha$ (deg)")
        else:  # the hold: the angle range of what the states do after the transient
            ax.set_ylim(0, _ylim_top(alpha[:, sel], threshold_deg, 1.15))
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        if panel_titles and zoom_s is not None:
            ax.set_title(f"transient: {lo:g}-{hi:g} s" if k == 0 else f"hold: {lo:g}-{hi:g} s "
                         "(angle axis rescaled)", fontsize=8)
    handles, texts = axes[0].get_legend_handles_labels()
    return axes, handles, texts


def save(fig, stem: str | Path) -> list[Path]:
    """``<stem>.png`` and ``<stem>.pdf``, byte for byte the same for the same figure (no creation
    date in the PDF), so a regenerated report bundle changes only where its figures do."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = [stem.with_name(stem.name + ".png"), stem.with_name(stem.name + ".pdf")]
    for p in out:
        fig.savefig(p, metadata={"CreationDate": None} if p.suffix == ".pdf" else None)
    return out


def trace_figure(time_s: np.ndarray, alpha_deg: np.ndarray, *, title: str = "", threshold_deg: float = 10.0,
                 labels: Sequence[str] | None = None):
    """The alpha(t) figure (a matplotlib Figure, not saved): :func:`draw_trace`, the legend below the
    axes, the title above them, wrapped to the figure's width."""
    plt = _pyplot()
    alpha = np.atleast_2d(alpha_deg)
    split = zoom_window(np.asarray(time_s)) is not None
    fig = plt.figure(figsize=(10 if split else 8, 4.6), dpi=120, layout="constrained")
    _axes, handles, texts = draw_trace(fig, time_s, alpha, threshold_deg=threshold_deg, labels=labels)
    fig.legend(handles, texts, loc="outside lower center", ncol=min(len(texts), 7), fontsize=7, frameon=False)
    if title:
        fig.suptitle(wrap_title(title, 110 if split else 85), fontsize=10)
    return fig


def plot_trace(time_s: np.ndarray, alpha_deg: np.ndarray, path_stem: str | Path, *, title: str = "",
               threshold_deg: float = 10.0, labels: Sequence[str] | None = None) -> list[Path]:
    """alpha(t) for each initial state with the threshold line; writes ``<stem>.png`` and ``.pdf``.

    The paper's figure: "The evaluation of the angle difference alpha in various initial
    conditions", a red line at alpha_max = 10 deg (the antenna half-beamwidth).
    """
    plt = _pyplot()
    fig = trace_figure(time_s, alpha_deg, title=title, threshold_deg=threshold_deg, labels=labels)
    out = save(fig, path_stem)
    plt.close(fig)
    return out
