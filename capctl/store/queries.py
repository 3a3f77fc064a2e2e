"""Read-only queries for the reports: values out, nothing written.

Everything the tables and figures of :mod:`capctl.report` read from the results database goes
through here (and :mod:`capctl.store.repo` for artifacts). Runs come out as the store's one read
model, :class:`~capctl.store.records.RunRecord` (``RunRow``, the name the reports use). SQL is
portable SQLAlchemy (SQLite and PostgreSQL).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC
from typing import Any

from sqlalchemy import func, select

from capctl.store.db import Store
from capctl.store.models import Artifact, EvalResult, Metric, Run
from capctl.store.records import RunRecord, load_runs

__all__ = ["RunRow", "EvalMeans", "runs", "eval_means", "eval_rows", "metric_series", "artifact_of", "METRIC_COLUMNS",
           "CLOCK_UNIX", "CLOCK_TRAIN", "CLOCK_PEERS", "RESUMED_AT", "run_clock", "train_seconds", "resumes"]

#: eval_results column -> report column.
METRIC_COLUMNS = {"rms_deg": "RMS", "duty_cycle": "duty cycle", "max_deg": "max", "min_deg": "min"}


#: The metrics of a training's clock, which an expert's or learner's recorder writes at each
#: checkpoint and at its end (``capctl.pipeline.runs.RunRecorder.clock``): the wall time then (unix
#: seconds), and the seconds spent training the steps kept so far, over all the processes that
#: trained them (a resume goes on from the value at its checkpoint; steps a stop lost are not in
#: it). They travel with the curve into a bundle, which leaves the checkpoints behind, so what a
#: run cost outlives the machine that trained it (``docs/results.md``, "What the campaign cost").
CLOCK_UNIX, CLOCK_TRAIN = "clock/unix_s", "clock/train_s"
#: Beside them since session 26: how many runs the process that trained up to that checkpoint
#: trained together (a lockstep group's size; 1 alone), so that a run's share of a core is recorded,
#: not guessed from checkpoints that happen to fall together (two lone runs started together do).
CLOCK_PEERS = "clock/peers"

#: A training's resumes (since session 24): at each, a point at the step it went on from (the value
#: is that step too; 0 for a restart from scratch), written after its curve is cut back to that
#: step, so a curve records every resume its kept steps went through (in a bundle too).
RESUMED_AT = "resume/from_step"


#: the reports' name of a run record
RunRow = RunRecord


@dataclass(frozen=True)
class EvalMeans:
    """An evaluation run's metrics averaged over its initial states."""

    run_id: int
    n_states: int
    means: dict[str, float] = field(hash=False, compare=False)  # report column -> mean


def runs(store: Store, kinds: Iterable[str] | None = None) -> list[RunRow]:
    """Every run (of these kinds), oldest first."""
    with store.session() as s:
        return load_runs(s, *([] if kinds is None else [Run.kind.in_(list(kinds))]))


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


def run_clock(store: Store, run_id: int) -> list[tuple[int, float]]:
    """[(step, unix seconds)] of a training, by step: its recorded clock (:data:`CLOCK_UNIX`), and
    for the steps it has none (a run trained, or begun, before the clock was recorded) the times its
    checkpoints were saved (a working database's: a bundle leaves checkpoints out)."""
    with store.session() as s:
        q = (select(Artifact.step, Artifact.created_at)
             .where(Artifact.run_id == run_id, Artifact.kind == "checkpoint", Artifact.step.is_not(None)))
        points = {int(st): t.replace(tzinfo=UTC).timestamp() for st, t in s.execute(q)}  # stored naive, in UTC
    points.update(zip(*metric_series(store, run_id, CLOCK_UNIX)))
    return sorted(points.items())


def resumes(store: Store, run_id: int) -> list[int]:
    """The steps a training resumed from (:data:`RESUMED_AT`), in order; [] for one never resumed
    or resumed before session 24 recorded it."""
    steps, _ = metric_series(store, run_id, RESUMED_AT)
    return [int(x) for x in steps]


def train_seconds(store: Store, run_id: int) -> float | None:
    """The seconds a training spent on the steps it kept (:data:`CLOCK_TRAIN` at its last step), or
    None for a run that recorded no clock."""
    _, vals = metric_series(store, run_id, CLOCK_TRAIN)
    return vals[-1] if vals else None
