"""Repository functions of runs, artifacts, metrics and evaluations. Callers pass plain values and get
values back (runs as :class:`~capctl.store.records.RunRecord`). All of capctl's SQL is under
:mod:`capctl.store`: this module, :mod:`~capctl.store.jobs` (the queue's), :mod:`~capctl.store.queries`
(the reports'), :mod:`~capctl.store.bundle` (bundles'), :mod:`~capctl.store.db` (the schema's)."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import case, delete, func, select, update

from capctl.errors import CapctlError, UserError
from capctl.store.db import Store, retry_on_conflict, utcnow
from capctl.store.liveness import (
    STALE_AFTER_S,
    dead_reason,
    end_own_runs,
    mark_process_runs_stale,
    mark_stale_runs,
    parse_process,
    process_name,
    this_host,
)
from capctl.store.models import Artifact, EvalResult, Experiment, Metric, Run
from capctl.store.records import RunRecord, load_runs

__all__ = [
    "config_hash", "sha256_file", "ensure_experiment", "create_run", "finish_run", "end_run", "heartbeat",
    "add_artifact", "verified_artifact_path", "add_metrics", "add_eval_results", "find_run", "get_run",
    "list_runs", "mark_stale_runs", "latest_artifact", "metrics_of", "STALE_AFTER_S", "this_host", "process_name",
    "parse_process", "dead_reason", "end_own_runs", "mark_process_runs_stale",
]

def config_hash(config: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a resolved config."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """sha256 of a file; of a directory, over its files' relative paths and contents, in order."""
    p = Path(path)
    if p.is_dir():
        h = hashlib.sha256()
        for f in sorted(x for x in p.rglob("*") if x.is_file()):
            h.update(f.relative_to(p).as_posix().encode() + b"\0" + sha256_file(f).encode())
        return h.hexdigest()
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


def ensure_experiment(store: Store, key: str, number: int, variant: str, description: str,
                      perturbations: Sequence[str]) -> int:
    """The id of experiment ``key``'s row, made if there is none, its description brought up to date.

    Two processes starting runs of a new experiment at once (the two workers of ``capctl run`` on a
    fresh database) may both find no row: the one whose insert loses on the unique key reads the
    winner's row instead of failing its job (until session 29 that cost the job an attempt)."""
    def once() -> int:
        with store.session() as s:
            row = s.scalar(select(Experiment).where(Experiment.key == key))
            if row is None:
                row = Experiment(key=key, number=number, variant=variant, description=description,
                                 perturbations=list(perturbations))
                s.add(row)
                s.flush()
            else:
                row.description, row.perturbations = description, list(perturbations)
            return row.id

    return retry_on_conflict(once)


def create_run(store: Store, *, name: str, kind: str, experiment_id: int, config: dict[str, Any],
               versions: dict[str, str], git_commit: str | None, seed: int | None = None,
               algo: str | None = None, reward: str | None = None, profile: str | None = None,
               total_timesteps: int | None = None, parent_run_id: int | None = None) -> int:
    now = utcnow()
    with store.session() as s:
        run = Run(name=name, kind=kind, experiment_id=experiment_id, parent_run_id=parent_run_id, status="running",
                  algo=algo, reward=reward, profile=profile, seed=seed, total_timesteps=total_timesteps,
                  timesteps_done=0, config=config, config_hash=config_hash(config), versions=versions,
                  git_commit=git_commit, host=this_host(), pid=os.getpid(), started_at=now,
                  heartbeat_at=now)
        s.add(run)
        s.flush()
        return run.id


def reopen_run(store: Store, run_id: int) -> None:
    """Mark an interrupted run running again (``--resume``): same id, same curve."""
    with store.session() as s:
        s.execute(update(Run).where(Run.id == run_id).values(status="running", ended_at=None, error=None,
                                                            heartbeat_at=utcnow(), pid=os.getpid(),
                                                            host=this_host()))


def _run_row(run_id: int, own: bool) -> tuple:
    """The run's row; ``own``: only while this process holds it (its ``host`` and ``pid``, which a
    resume by another process, :func:`reopen_run`, makes that one's)."""
    q = (Run.id == run_id,)
    return (*q, Run.host == this_host(), Run.pid == os.getpid()) if own else q


def heartbeat(store: Store, run_id: int, timesteps_done: int | None = None, *, own: bool = False) -> bool:
    """The run's heartbeat (and steps done); ``own``: see :func:`_run_row`. Whether a row was written.

    An own heartbeat also sets a run that was marked stale for its silence (its process paused, a
    slow database) running again: the row still names this process, so nobody else holds it. A run
    whose job was handed back names no process (:func:`~capctl.store.liveness.mark_process_runs_stale`),
    so its old process's heartbeat writes nothing."""
    values: dict[str, Any] = {"heartbeat_at": utcnow()}
    if timesteps_done is not None:
        values["timesteps_done"] = timesteps_done
    if own:
        stale = Run.status == "stale"
        values["status"] = case((stale, "running"), else_=Run.status)
        values["error"] = case((stale, None), else_=Run.error)
    with store.session() as s:
        return s.execute(update(Run).where(*_run_row(run_id, own)).values(**values)).rowcount == 1


def end_run(store: Store, run_id: int, status: str, error: str | None = None,
            timesteps_done: int | None = None, *, own: bool = False) -> bool:
    """The run ended with ``status``; ``own``: see :func:`_run_row`. Whether a row was written."""
    values: dict[str, Any] = {"status": status, "ended_at": utcnow(), "error": error, "heartbeat_at": utcnow()}
    if timesteps_done is not None:
        values["timesteps_done"] = timesteps_done
    with store.session() as s:
        return s.execute(update(Run).where(*_run_row(run_id, own)).values(**values)).rowcount == 1


def finish_run(store: Store, run_id: int, timesteps_done: int | None = None, *, own: bool = False) -> bool:
    return end_run(store, run_id, "finished", timesteps_done=timesteps_done, own=own)


def add_artifact(store: Store, run_id: int, kind: str, path: str | os.PathLike[str], step: int | None = None,
                 meta: dict | None = None) -> int:
    """Record a file under the results directory (path stored relative to it) with its sha256."""
    p = Path(path).resolve()
    root = store.results_dir.resolve()
    try:
        rel = p.relative_to(root).as_posix()
    except ValueError:
        raise CapctlError(f"artifact {p} is not under the results directory {root}") from None
    with store.session() as s:
        old = s.scalar(select(Artifact).where(Artifact.run_id == run_id, Artifact.path == rel))
        if old is not None:
            s.delete(old)
            s.flush()
        a = Artifact(run_id=run_id, kind=kind, path=rel, sha256=sha256_file(p), size=_size(p), step=step,
                     created_at=utcnow(), meta=meta)
        s.add(a)
        s.flush()
        return a.id


def remove_artifact(store: Store, artifact_id: int) -> None:
    with store.session() as s:
        s.execute(delete(Artifact).where(Artifact.id == artifact_id))


def latest_artifact(store: Store, run_id: int, kind: str) -> Artifact | None:
    with store.session() as s:
        return s.scalar(select(Artifact).where(Artifact.run_id == run_id, Artifact.kind == kind)
                        .order_by(Artifact.step.desc().nulls_last(), Artifact.id.desc()).limit(1))


def checkpoints_since(store: Store, host: str, pid: int, kind: str, experiment_key: str, since,
                      seed: int | None = None) -> list[tuple[int, int]]:
    """(run id, step) of each checkpoint recorded at or after ``since`` by a run of this kind and
    experiment (and seed, if given) that the process ``host:pid`` had open, newest step first:
    whether a worker's job made progress before the worker died."""
    q = (select(Artifact.run_id, Artifact.step).join(Run, Run.id == Artifact.run_id)
         .join(Experiment, Experiment.id == Run.experiment_id)
         .where(Run.host == host, Run.pid == pid, Run.kind == kind, Experiment.key == experiment_key,
                Artifact.kind == "checkpoint", Artifact.step.is_not(None), Artifact.created_at >= since))
    if seed is not None:
        q = q.where(Run.seed == seed)
    with store.session() as s:
        return [(int(r), int(st)) for r, st in s.execute(q.order_by(Artifact.step.desc()))]


def artifacts_of(store: Store, run_id: int, kind: str | None = None) -> list[Artifact]:
    with store.session() as s:
        q = select(Artifact).where(Artifact.run_id == run_id)
        if kind is not None:
            q = q.where(Artifact.kind == kind)
        return list(s.scalars(q.order_by(Artifact.step.desc().nulls_last(), Artifact.id.desc())))


def verified_artifact_path(store: Store, artifact: Artifact) -> Path:
    """The artifact's file, only if it still has the sha256 the database recorded.

    SB3 zips and replay-buffer pickles can carry pickled code: capctl never loads a file the
    database did not record, nor one that changed since.
    """
    p = store.results_dir / artifact.path
    if not p.exists():
        raise CapctlError(f"artifact {artifact.id} ({artifact.path}) is missing from {store.results_dir}")
    digest = sha256_file(p)
    if digest != artifact.sha256:
        raise CapctlError(f"artifact {artifact.id} ({artifact.path}) changed since it was recorded "
                          f"(sha256 {digest[:12]}... != {artifact.sha256[:12]}...): refusing to load it")
    return p


def add_metrics(store: Store, run_id: int, rows: Iterable[tuple[int, str, float]]) -> None:
    rows = list(rows)
    if not rows:
        return
    with store.session() as s:
        s.execute(Metric.__table__.insert(), [{"run_id": run_id, "step": int(st), "name": n, "value": float(v)}
                                              for st, n, v in rows])
    for sink in store.metric_sinks:  # views of the curve (--tensorboard), once it is recorded
        sink(run_id, rows)


def metrics_of(store: Store, run_id: int, name: str | None = None) -> list[tuple[int, str, float]]:
    with store.session() as s:
        q = select(Metric.step, Metric.name, Metric.value).where(Metric.run_id == run_id)
        if name is not None:
            q = q.where(Metric.name == name)
        return [tuple(r) for r in s.execute(q.order_by(Metric.name, Metric.step, Metric.id))]


def metric_summary(store: Store, run_id: int) -> list[tuple[str, int, float]]:
    """(name, count, last value) per metric name."""
    with store.session() as s:
        names = s.execute(select(Metric.name, func.count()).where(Metric.run_id == run_id).group_by(Metric.name))
        out = []
        for name, count in names:
            last = s.scalar(select(Metric.value).where(Metric.run_id == run_id, Metric.name == name)
                            .order_by(Metric.step.desc(), Metric.id.desc()).limit(1))
            out.append((name, int(count), float(last)))
        return out


def add_eval_results(store: Store, run_id: int, rows: Sequence[dict[str, Any]]) -> None:
    with store.session() as s:
        for r in rows:
            s.add(EvalResult(run_id=run_id, **r))


def find_run(store: Store, config_hash_: str, kind: str, statuses: Sequence[str]) -> RunRecord | None:
    """The newest run of this kind and config in one of the given statuses."""
    with store.session() as s:
        found = load_runs(s, Run.config_hash == config_hash_, Run.kind == kind, Run.status.in_(list(statuses)),
                          newest_first=True, limit=1)
        return found[0] if found else None


def get_run(store: Store, run_id: int) -> RunRecord:
    """The run, with its artifacts and per-state evaluation rows."""
    with store.session() as s:
        found = load_runs(s, Run.id == run_id, with_rows=True)
        if not found:
            raise UserError(f"run {run_id} is not in {store.url}")
        return found[0]


def list_runs(store: Store, kind: str | None = None, experiment_key: str | None = None,
              status: str | None = None) -> list[RunRecord]:
    """The runs (of this kind, experiment, status), oldest first."""
    where = []
    if kind:
        where.append(Run.kind == kind)
    if experiment_key:
        where.append(Experiment.key == experiment_key)
    if status:
        where.append(Run.status == status)
    with store.session() as s:
        return load_runs(s, *where)


def delete_metrics_after(store: Store, run_id: int, step: int) -> None:
    """Drop curve points past a checkpoint, so a resumed run's curve continues without duplicates."""
    with store.session() as s:
        s.execute(delete(Metric).where(Metric.run_id == run_id, Metric.step > step))


def resume_from(store: Store, run_id: int, step: int) -> None:
    """A training resumes from ``step`` (0: from scratch): its curve cut back to it, and the resume
    recorded there (``capctl.store.queries.RESUMED_AT``)."""
    from capctl.store.queries import RESUMED_AT

    delete_metrics_after(store, run_id, step)
    add_metrics(store, run_id, [(step, RESUMED_AT, float(step))])


def run_counts(store: Store) -> dict[str, dict[str, dict[str, int]]]:
    """{experiment key: {kind: {status: count}}}."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    with store.session() as s:
        q = (select(Experiment.key, Run.kind, Run.status, func.count()).join(Run)
             .group_by(Experiment.key, Run.kind, Run.status))
        for key, kind, status, n in s.execute(q):
            out.setdefault(key, {}).setdefault(kind, {})[status] = int(n)
    return out
