"""What the figure modules share: the :class:`Figure` a figure function returns, the catalog it
chooses runs from (a store's, or one already read), saving (PNG and PDF side by side), and the
learning curves' smoothing and seed band.

The figures: :mod:`capctl.report.traces` (one evaluation's alpha(t); the one trace loader),
:mod:`capctl.report.groups` (a panel per experiment of a group), :mod:`capctl.report.curves`
(learner vs expert, the ablations) and :mod:`capctl.report.run_curves` (chosen runs by trainer);
the plotting style is :mod:`capctl.report.figures`. Neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capctl.config import Matrix
from capctl.report.figures import save
from capctl.report.tables import Catalog, Missing
from capctl.store.db import Store

__all__ = ["Figure"]


@dataclass
class Figure:
    """What a figure function wrote, and the runs it would have drawn but could not."""

    paths: list[Path]
    title: str
    missing: list[Missing] = field(default_factory=list)


def _cat(store: Store | Catalog, matrix: Matrix) -> Catalog:
    return store if isinstance(store, Catalog) else Catalog(store, matrix)


def _save(fig, stem: Path) -> list[Path]:
    return save(fig, stem)



def _smooth(values: Sequence[float], window: int) -> np.ndarray:
    import pandas as pd

    return pd.Series(values, dtype=float).rolling(window, min_periods=1).mean().to_numpy()


def _band(lines: list[tuple[np.ndarray, np.ndarray]], n: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, sample std) of several curves on a common grid over the steps they all cover."""
    lo = max(float(s[0]) for s, _ in lines)
    hi = min(float(s[-1]) for s, _ in lines)
    if hi <= lo:  # no common span: the union, each curve held at its ends
        lo, hi = min(float(s[0]) for s, _ in lines), max(float(s[-1]) for s, _ in lines)
    grid = np.linspace(lo, hi, n) if hi > lo else np.array([lo])
    ys = np.stack([np.interp(grid, s.astype(float), y) for s, y in lines])
    return grid, ys.mean(axis=0), (ys.std(axis=0, ddof=1) if len(ys) > 1 else np.zeros_like(grid))


