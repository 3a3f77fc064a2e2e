"""Read-only queries for the reports: plain rows out, nothing written, no ORM objects kept alive.

Everything the tables and figures read from the results database goes through here (and
:mod:`capctl.store.repo` for artifacts). SQL is portable SQLAlchemy (SQLite and PostgreSQL).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import func, select

from capctl.store.db import Store
from capctl.store.models import Artifact, EvalResult, Experiment, Metric, Run

__all__ = ["RunRow", "EvalMeans", "runs", "eval_means", "eval_rows", "metric_series", "artifact_of", "METRIC_COLUMNS"]

#: eval_results column -> report column.
METRIC_COLUMNS = {"rms_deg": "RMS", "duty_cycle": "duty cycle", "max_deg": "max", "min_deg": "min"}


@dataclass(frozen=True)
class RunRow:
    """What the reports need of a run (a detached, immutable copy of its row)."""

    id: int
    kind: str
    status: str
    exp_key: str
    exp_number: int
    exp_variant: str
    exp_description: str
    parent_run_id: int | None
    profile: str | None
    seed: int | None
    algo: str | None
    reward: str | None
    started_at: datetime
    timesteps_done: int = 0
    config: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)

    @property
    def exp_label(self) -> str:
        """``exp02``, ``exp11-1e-2`` (the file-name label of the experiment)."""
        return f"exp{self.exp_number:02d}" + ("" if self.exp_key == str(self.exp_number) else f"-{self.exp_variant}")


@dataclass(frozen=True)
class EvalMeans:
    """An evaluation run's metrics averaged over its initial states."""

    run_id: int
    n_states: int
    means: dict[str, float] = field(hash=False, compare=False)  # report column -> mean


def runs(store: Store, kinds: Iterable[str] | None = None) -> list[RunRow]:
    """Every run (of these kinds), oldest first."""
    with store.session() as s:
        q = (select(Run.id, Run.kind, Run.status, Experiment.key, Experiment.number, Experiment.variant,
                    Experiment.description, Run.parent_run_id, Run.profile, Run.seed, Run.algo, Run.reward,
                    Run.started_at, Run.timesteps_done, Run.config)
             .join(Experiment, Run.experiment_id == Experiment.id))
        if kinds is not None:
            q = q.where(Run.kind.in_(list(kinds)))
        return [RunRow(id=r[0], kind=r[1], status=r[2], exp_key=r[3], exp_number=r[4], exp_variant=r[5],
                       exp_description=r[6], parent_run_id=r[7], profile=r[8], seed=r[9], algo=r[10],
                       reward=r[11], started_at=r[12], timesteps_done=int(r[13] or 0),
                       config=dict(r[14] or {}))
                for r in s.execute(q.order_by(Run.id))]


def eval_means(store: Store, run_ids: Iterable[int] | None = None) -> dict[int, EvalMeans]:
    """{evaluation run id: its four metrics averaged over its initial states}."""
    cols = [func.avg(getattr(EvalResult, c)) for c in METRIC_COLUMNS]
    with store.session() as s:
        q = select(EvalResult.run_id, func.count(), *cols).group_by(EvalResult.run_id)
        if run_ids is not None:
            ids = list(run_ids)
            if not ids:
                return {}
            q = q.where(EvalResult.run_id.in_(ids))
        out = {}
        for row in s.execute(q):
            out[int(row[0])] = EvalMeans(int(row[0]), int(row[1]),
                                         {name: float(v) for name, v in zip(METRIC_COLUMNS.values(), row[2:])})
        return out


def eval_rows(store: Store, run_id: int) -> list[dict[str, Any]]:
    """The per-initial-state rows of one evaluation, in state order."""
    keys = ("state_index", "initial_error_deg", "rms_deg", "duty_cycle", "max_deg", "min_deg", "episode_return",
            "rate_limit_exceeded_s")
    with store.session() as s:
        q = select(*[getattr(EvalResult, k) for k in keys]).where(EvalResult.run_id == run_id)
        return [dict(zip(keys, r)) for r in s.execute(q.order_by(EvalResult.state_index))]


def metric_series(store: Store, run_id: int, name: str) -> tuple[list[int], list[float]]:
    """(steps, values) of one learning-curve metric of a run, by step."""
    with store.session() as s:
        q = (select(Metric.step, Metric.value).where(Metric.run_id == run_id, Metric.name == name)
             .order_by(Metric.step, Metric.id))
        rows = list(s.execute(q))
    return [int(r[0]) for r in rows], [float(r[1]) for r in rows]


def artifact_of(store: Store, run_id: int, kind: str) -> Artifact | None:
    """The newest artifact of this kind of a run (its row: load the file with repo.verified_artifact_path)."""
    with store.session() as s:
        return s.scalar(select(Artifact).where(Artifact.run_id == run_id, Artifact.kind == kind)
                        .order_by(Artifact.step.desc().nulls_last(), Artifact.id.desc()).limit(1))
