"""A re-evaluation against the stored evaluation of the same identity (``capctl evaluate --force``)."""

from __future__ import annotations

import math

from sqlalchemy import select

from capctl.store.bundle.rows import _eval_tuples
from capctl.store.db import Store
from capctl.store.models import Run


def compare_with_stored(store: Store, eval_run_id: int) -> tuple[int, float] | None:
    """(older evaluation of the same identity, max |difference| of its per-state numbers), or None
    when ``eval_run_id`` is the first evaluation of its config (``capctl evaluate --force`` prints it)."""
    with store.session() as s:
        ev = s.get(Run, eval_run_id)
        if ev is None or ev.kind != "evaluation":
            return None
        q = select(Run.id).where(Run.config_hash == ev.config_hash, Run.kind == "evaluation",
                                 Run.status == "finished", Run.id != ev.id)
        older = s.scalar(q.order_by(Run.id.desc()).limit(1))
        if older is None:
            return None
        a, b = _eval_tuples(s, ev.id), _eval_tuples(s, older)
    if len(a) != len(b):
        return older, math.inf
    diffs = [abs(float(x) - float(y)) for ra, rb in zip(a, b) for x, y in zip(ra, rb)
             if x is not None and y is not None]
    return older, max(diffs, default=0.0)
