"""The one read model of a run: a frozen, detached copy of its row and its experiment's, as every
reader gets it (the pipeline, the queue, the CLI and the reports alike).

The store's functions that return runs (:func:`capctl.store.repo.get_run`, ``find_run``,
``list_runs``, :func:`capctl.store.queries.runs`) build :class:`RunRecord` values here, from one
query (:func:`load_runs`); no ORM object of a run leaves :mod:`capctl.store`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from capctl.errors import CapctlError
from capctl.store.models import Experiment, Run

__all__ = ["ExperimentRecord", "RunRecord", "load_runs"]


@dataclass(frozen=True)
class ExperimentRecord:
    """The experiment a run belongs to (``run.experiment.key``, as the ORM row had it)."""

    key: str
    number: int
    variant: str
    description: str


@dataclass(frozen=True)
class RunRecord:
    """A run as recorded: every column of its row, its experiment's key, number, variant and
    description (``exp_key``...; ``experiment`` groups them), and, from :func:`repo.get_run`
    only, its artifacts and per-state evaluation rows (detached rows)."""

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
    name: str | None = None
    experiment_id: int | None = None
    total_timesteps: int | None = None
    config_hash: str | None = None
    versions: dict[str, str] = field(default_factory=dict, hash=False, compare=False)
    git_commit: str | None = None
    host: str | None = None
    pid: int | None = None
    ended_at: datetime | None = None
    heartbeat_at: datetime | None = None
    error: str | None = None
    _artifacts: tuple | None = field(default=None, hash=False, compare=False, repr=False)
    _evaluations: tuple | None = field(default=None, hash=False, compare=False, repr=False)

    @property
    def experiment(self) -> ExperimentRecord:
        return ExperimentRecord(self.exp_key, self.exp_number, self.exp_variant, self.exp_description)

    @property
    def exp_label(self) -> str:
        """``exp02``, ``exp11-1e-2`` (the file-name label of the experiment)."""
        return f"exp{self.exp_number:02d}" + ("" if self.exp_key == str(self.exp_number) else f"-{self.exp_variant}")

    @property
    def artifacts(self) -> tuple:
        """Its artifact rows, oldest first (a record of :func:`repo.get_run` only)."""
        return self._loaded(self._artifacts, "artifacts")

    @property
    def evaluations(self) -> tuple:
        """Its per-state evaluation rows, in state order (a record of :func:`repo.get_run` only)."""
        return self._loaded(self._evaluations, "evaluations")

    def _loaded(self, rows: tuple | None, what: str) -> tuple:
        if rows is None:
            raise CapctlError(f"the {what} of run {self.id} were not loaded with it (read it with repo.get_run)")
        return rows


_COLUMNS = ("id", "kind", "status", "parent_run_id", "profile", "seed", "algo", "reward", "started_at", "name",
            "experiment_id", "total_timesteps", "config_hash", "git_commit", "host", "pid", "ended_at",
            "heartbeat_at", "error")


def _record(run: Run, e: Experiment, with_rows: bool) -> RunRecord:
    return RunRecord(**{c: getattr(run, c) for c in _COLUMNS}, exp_key=e.key, exp_number=e.number,
                     exp_variant=e.variant, exp_description=e.description,
                     timesteps_done=int(run.timesteps_done or 0), config=dict(run.config or {}),
                     versions=dict(run.versions or {}),
                     _artifacts=tuple(run.artifacts) if with_rows else None,
                     _evaluations=tuple(run.evaluations) if with_rows else None)


def load_runs(s: Session, *where, newest_first: bool = False, limit: int | None = None,
              with_rows: bool = False) -> list[RunRecord]:
    """The runs matching ``where`` (SQLAlchemy conditions on :class:`Run` and :class:`Experiment`)
    as records, by id; ``with_rows``: with their artifacts and evaluation rows."""
    q = select(Run, Experiment).join(Experiment, Run.experiment_id == Experiment.id).where(*where)
    q = q.order_by(Run.id.desc() if newest_first else Run.id)
    if limit is not None:
        q = q.limit(limit)
    return [_record(run, e, with_rows) for run, e in s.execute(q)]
