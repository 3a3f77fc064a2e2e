"""What every part of a results bundle shares: its files' names and limits, its reports, the rows
of runs read as plain values, and the comparison of two runs' stored results (the package's
docstring, :mod:`capctl.store.bundle`, says what a bundle is)."""

from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import select

from capctl.errors import UserError
from capctl.store.db import Store
from capctl.store.models import Artifact, EvalResult, Experiment, Metric, Run

BUNDLE_FILE = "bundle.json"
DB_FILE = "capctl.db"
BUNDLE_FORMAT = "capctl-bundle"
BUNDLE_VERSION = 1
MAX_FILE_BYTES = 50 * 1024 * 1024  # no file of a bundle is larger (git hosts refuse or warn beyond this)
#: the config keys that hold another run's id
REF_KEYS = ("expert_run", "rollout_run", "policy_run")
#: dependencies first: an expert before its rollouts, rollouts before learners, evaluations last
KIND_ORDER = {"expert": 0, "rollout": 1, "learner": 2, "evaluation": 3}
#: artifact kind -> bundle directory; the only files a bundle ships (none of them carries pickled code)
SHIPPED_DIRS = {"model": "models", "policy": "models", "trace": "traces"}
#: two stored results of one identity are the same when every number agrees this closely (abs and rel)
RESULT_TOLERANCE = 1e-6
_EVAL_COLUMNS = ("initial_error_deg", "rms_deg", "duty_cycle", "max_deg", "min_deg", "episode_return",
                 "rate_limit_exceeded_s")
_RUN_COLUMNS = ("name", "kind", "status", "algo", "reward", "profile", "seed", "total_timesteps", "timesteps_done",
                "versions", "git_commit", "host", "pid", "started_at", "ended_at", "heartbeat_at", "error")


class BundleError(UserError):
    """A bundle that cannot be written or merged: one message, nothing written."""


@dataclass
class _File:
    """A file to ship with a run: its artifact row's fields and where its bytes come from."""

    kind: str
    step: int | None
    meta: dict | None
    created_at: Any
    suffix: str
    source: Path | None = None  # a verified file, copied as it is
    produce: Callable[[], bytes] | None = None  # or bytes made on demand (a weights-only model)
    sha256: str | None = None  # known when ``source`` is given

    def data(self) -> tuple[bytes | Path, str, int]:
        if self.source is not None:
            return self.source, str(self.sha256), self.source.stat().st_size
        import hashlib

        b = self.produce()
        return b, hashlib.sha256(b).hexdigest(), len(b)


@dataclass
class MergeReport:
    """What a merge did: runs added (by kind), runs already there, files written, and the id map."""

    added: dict[str, int] = field(default_factory=dict)
    matched: int = 0
    files_written: int = 0
    bytes_written: int = 0
    id_map: dict[int, int] = field(default_factory=dict)  # source run id -> target run id

    @property
    def n_added(self) -> int:
        return sum(self.added.values())


@dataclass
class ExportReport:
    merge: MergeReport
    out: Path
    runs: dict[str, int]  # the bundle's runs by kind, after the export
    files: int
    file_bytes: int
    db_bytes: int
    largest_file: int
    left_out: dict[str, list[int]]  # artifact kind -> [files, bytes] not shipped, of the runs exported now



# ------------------------------------------------------------------------------------ reading rows
def _run_rows(store: Store, ids: Iterable[int] | None = None) -> dict[int, dict[str, Any]]:
    """Plain copies of runs (with their experiment's row) by id."""
    with store.session() as s:
        q = select(Run, Experiment).join(Experiment, Run.experiment_id == Experiment.id)
        if ids is not None:
            q = q.where(Run.id.in_(list(ids)))
        out = {}
        for run, e in s.execute(q):
            d = {c: getattr(run, c) for c in _RUN_COLUMNS}
            d.update(id=run.id, parent_run_id=run.parent_run_id, config=copy.deepcopy(run.config),
                     config_hash=run.config_hash,
                     experiment={"key": e.key, "number": e.number, "variant": e.variant,
                                 "description": e.description, "perturbations": list(e.perturbations)})
            out[run.id] = d
        return out


def _eval_tuples(s, run_id: int) -> list[tuple]:
    rows = s.scalars(select(EvalResult).where(EvalResult.run_id == run_id).order_by(EvalResult.state_index))
    return [(r.state_index, *(getattr(r, c) for c in _EVAL_COLUMNS)) for r in rows]


def _handed_on(s, run_id: int) -> Artifact | None:
    """The weights a run hands on: its newest ``model`` artifact (a BC learner: ``policy``)."""
    for kind in ("model", "policy"):
        a = s.scalar(select(Artifact).where(Artifact.run_id == run_id, Artifact.kind == kind)
                     .order_by(Artifact.step.desc().nulls_last(), Artifact.id.desc()).limit(1))
        if a is not None:
            return a
    return None


def _fingerprint(s, run_id: int, kind: str) -> tuple[str, Any]:
    """A run's stored result, for telling two runs of one identity apart (see the module docstring)."""
    if kind in ("expert", "learner"):
        a = _handed_on(s, run_id)
        return "model", None if a is None else (a.meta or {}).get("source_sha256", a.sha256)
    if kind == "evaluation":
        return "per-state results", _eval_tuples(s, run_id)
    q = select(Metric.name, Metric.value).where(Metric.run_id == run_id, Metric.name.like("rollout/%"))
    return "rollout statistics", sorted(s.execute(q.order_by(Metric.name, Metric.id)))


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None or isinstance(a, str) or isinstance(b, str):
            return False
        return math.isclose(float(a), float(b), rel_tol=RESULT_TOLERANCE, abs_tol=RESULT_TOLERANCE)
    return a == b


def _difference(what: str, a: Any, b: Any) -> str:
    if what == "model":
        return f"a different model (sha256 {str(a)[:12]}... here, {str(b)[:12]}... there)"
    if len(a) != len(b):
        return f"different {what} ({len(a)} rows here, {len(b)} there)"
    for x, y in zip(a, b):
        if not _close(x, y):
            return f"different {what} ({x} here, {y} there)"
    return f"different {what}"


def is_bundle(path: str | os.PathLike[str]) -> bool:
    p = Path(path) / BUNDLE_FILE
    try:
        return json.loads(p.read_text(encoding="utf-8")).get("format") == BUNDLE_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _slim_format() -> str:
    from capctl.agents.slim import FORMAT

    return FORMAT


def _sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"
