"""Figures in the paper's style (matplotlib, PNG and PDF). Imports neither torch nor MuJoCo."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["plot_trace"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trace(time_s: np.ndarray, alpha_deg: np.ndarray, path_stem: str | Path, *, title: str = "",
               threshold_deg: float = 10.0, labels: Sequence[str] | None = None) -> list[Path]:
    """alpha(t) for each initial state with the threshold line; writes ``<stem>.png`` and ``.pdf``.

    The paper's figure: "The evaluation of the angle difference alpha in various initial
    conditions", a red horizontal line at alpha_max = 10 deg (the antenna half-beamwidth).
    """
    plt = _pyplot()
    alpha_deg = np.atleast_2d(alpha_deg)
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=120)
    for i, a in enumerate(alpha_deg):
        ax.plot(time_s, a, lw=1.0, label=labels[i] if labels else f"initial state {i + 1}")
    ax.axhline(threshold_deg, color="red", lw=1.2, label=f"{threshold_deg:g} deg threshold")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"$\alpha$ (deg)")
    ax.set_xlim(time_s[0], time_s[-1])
    ax.set_ylim(0, max(180.0 if alpha_deg.max() > 120 else 0, float(alpha_deg.max()) * 1.05, threshold_deg * 2))
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4, loc="upper right")
    fig.tight_layout()
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for p in out:
        fig.savefig(p)
    plt.close(fig)
    return out
