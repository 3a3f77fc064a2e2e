"""The results database schema (SQLAlchemy 2.x, portable SQL: SQLite and PostgreSQL).

One class per table, surrogate integer keys, natural keys as unique constraints, metrics stored
tall (one row per step and name) so that a new metric is not a migration.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

SCHEMA_VERSION = 2  # 1: runs, artifacts, metrics, evaluations; 2: + jobs, job_deps (the queue)

RUN_KINDS = ("expert", "rollout", "learner", "evaluation")
RUN_STATUSES = ("running", "finished", "failed", "interrupted", "stale")


class Base(DeclarativeBase):
    pass


class SchemaInfo(Base):
    """One row: the schema version this database was created with."""

    __tablename__ = "schema_info"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    created_at: Mapped[datetime] = mapped_column(DateTime, nullable=False)
    capctl_version: Mapped[str] = mapped_column(String(32), nullable=False)


class Experiment(Base):
    """A row of the paper's Table 1 (or a variant) as it stood in experiments.toml."""

    __tablename__ = "experiments"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(32), unique=True, nullable=False)
    number: Mapped[int] = mapped_column(Integer, nullable=False)
    variant: Mapped[str] = mapped_column(String(64), nullable=False)
    description: Mapped[str] = mapped_column(Text, nullable=False)
    perturbations: Mapped[list] = mapped_column(JSON, nullable=False)
    runs: Mapped[list[Run]] = relationship(back_populates="experiment")


class Run(Base):
    """One expert training, rollout, learner training or evaluation."""

    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id"), nullable=False)
    parent_run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id"), nullable=True)
    status: Mapped[str] = mapped_column(String(16), nullable=False)
    algo: Mapped[str | None] = mapped_column(String(32))
    reward: Mapped[str | None] = mapped_column(String(32))
    profile: Mapped[str | None] = mapped_column(String(32))
    seed: Mapped[int | None] = mapped_column(Integer)
    total_timesteps: Mapped[int | None] = mapped_column(Integer)
    timesteps_done: Mapped[int] = mapped_column(Integer, default=0, nullable=False)
    config: Mapped[dict] = mapped_column(JSON, nullable=False)
    config_hash: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    versions: Mapped[dict] = mapped_column(JSON, nullable=False)
    git_commit: Mapped[str | None] = mapped_column(String(64))
    host: Mapped[str | None] = mapped_column(String(255))
    pid: Mapped[int | None] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(DateTime, nullable=False)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime)
    error: Mapped[str | None] = mapped_column(Text)

    experiment: Mapped[Experiment] = relationship(back_populates="runs")
    artifacts: Mapped[list[Artifact]] = relationship(back_populates="run", order_by="Artifact.id")
    evaluations: Mapped[list[EvalResult]] = relationship(back_populates="run", order_by="EvalResult.state_index")


class Artifact(Base):
    """A file under the results directory, with the sha256 it had when recorded."""

    __tablename__ = "artifacts"
    __table_args__ = (UniqueConstraint("run_id", "path"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), nullable=False, index=True)
    kind: Mapped[str] = mapped_column(String(32), nullable=False)
    path: Mapped[str] = mapped_column(String(500), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    size: Mapped[int] = mapped_column(Integer, nullable=False)
    step: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime, nullable=False)
    meta: Mapped[dict | None] = mapped_column(JSON)
    run: Mapped[Run] = relationship(back_populates="artifacts")


class Metric(Base):
    """A learning-curve point: (run, step, name) -> value, stored tall."""

    __tablename__ = "metrics"
    __table_args__ = (Index("ix_metrics_run_name_step", "run_id", "name", "step"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), nullable=False)
    step: Mapped[int] = mapped_column(Integer, nullable=False)
    name: Mapped[str] = mapped_column(String(64), nullable=False)
    value: Mapped[float] = mapped_column(Float, nullable=False)


class EvalResult(Base):
    """The four metrics of one evaluation initial state (the alpha(t) trace is an artifact)."""

    __tablename__ = "eval_results"
    __table_args__ = (UniqueConstraint("run_id", "state_index"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), nullable=False)
    state_index: Mapped[int] = mapped_column(Integer, nullable=False)
    initial_error_deg: Mapped[float] = mapped_column(Float, nullable=False)
    rms_deg: Mapped[float] = mapped_column(Float, nullable=False)
    duty_cycle: Mapped[float] = mapped_column(Float, nullable=False)
    max_deg: Mapped[float] = mapped_column(Float, nullable=False)
    min_deg: Mapped[float] = mapped_column(Float, nullable=False)
    episode_return: Mapped[float] = mapped_column(Float, nullable=False)
    rate_limit_exceeded_s: Mapped[float | None] = mapped_column(Float)
    run: Mapped[Run] = relationship(back_populates="evaluations")


JOB_STAGES = ("expert", "rollout", "imitate", "evaluate")
JOB_STATUSES = ("queued", "running", "done", "failed")


class Job(Base):
    """A unit of the queue: one pipeline call with its arguments, and what became of it."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)  # sha256 of stage + spec
    stage: Mapped[str] = mapped_column(String(16), nullable=False, index=True)
    experiment: Mapped[str] = mapped_column(String(32), nullable=False)
    label: Mapped[str] = mapped_column(String(200), nullable=False)
    spec: Mapped[dict] = mapped_column(JSON, nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False, index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0, nullable=False)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3, nullable=False)
    worker: Mapped[str | None] = mapped_column(String(255))
    claimed_at: Mapped[datetime | None] = mapped_column(DateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime)
    created_at: Mapped[datetime] = mapped_column(DateTime, nullable=False)
    error: Mapped[str | None] = mapped_column(Text)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id"))


class JobDep(Base):
    """``job_id`` may start only when ``depends_on`` is done."""

    __tablename__ = "job_deps"
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), primary_key=True)
    depends_on: Mapped[int] = mapped_column(ForeignKey("jobs.id"), primary_key=True)
