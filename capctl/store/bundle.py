"""Results bundles: finished runs as a self-contained, git-friendly directory, and merging one into
any results database (docs/bundles.md).

A bundle is a results directory: ``capctl.db`` (the project's schema, SQLite), ``models/`` and
``traces/`` (files named by their sha256, written once) and ``bundle.json`` (what it holds, one run
a line). ``capctl --results DIR report ...`` reads it as it is.

* :func:`export_bundle` writes (or extends) one from a results database: the selected finished
  runs, what they depend on, their evaluations, curves and per-state results, the model each
  expert and learner hands on as a weights-only file (:mod:`capctl.agents.slim`) and each
  evaluation's alpha(t) trace. Checkpoints, replay buffers, discriminators and rollout
  trajectories stay behind (``capctl rollout`` remakes the trajectories from the shipped expert).
* :func:`import_bundle` merges one into any database. Runs are matched by identity, never by id:
  (kind, seed, config hash), where the config's references to other runs (``expert_run``,
  ``rollout_run``, ``policy_run``) are first rewritten to the ids those runs have in the target,
  so an identity is the run's config all the way down. A run whose identity is already stored
  with the same result (same model, same per-state metrics, same rollout statistics) is not added
  again; with a different result it is a conflict, and the whole bundle is refused. Every file's
  sha256 is checked before any row is written; rows go in one transaction.

Exporting into an existing bundle is importing into it, by the same rules.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from sqlalchemy import select, text

from capctl.errors import CapctlError, UserError
from capctl.store.db import Store, utcnow
from capctl.store.models import SCHEMA_VERSION, Artifact, EvalResult, Experiment, Metric, Run
from capctl.store.repo import config_hash, sha256_file

__all__ = ["BundleError", "ExportReport", "MergeReport", "export_bundle", "import_bundle", "select_runs",
           "is_bundle", "compare_with_stored", "BUNDLE_FILE", "DB_FILE", "MAX_FILE_BYTES", "RESULT_TOLERANCE"]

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


# ------------------------------------------------------------------------------------ merging
def _remapped(run: dict[str, Any], id_map: dict[int, int], where: str) -> tuple[dict[str, Any], int | None]:
    cfg = copy.deepcopy(run["config"])
    for k in REF_KEYS:
        ref = cfg.get(k)
        if ref is not None:
            if ref not in id_map:
                raise BundleError(f"run {run['id']} of {where} refers to run {ref} ({k}), which it does not hold")
            cfg[k] = id_map[ref]
    parent = run["parent_run_id"]
    if parent is not None:
        if parent not in id_map:
            raise BundleError(f"run {run['id']} of {where} refers to run {parent} (its parent), "
                              "which it does not hold")
        parent = id_map[parent]
    return cfg, parent


def _put(root: Path, rel: str, data: bytes | Path, sha: str, written: list[Path]) -> int:
    """Write a content-addressed file unless it is there already; bytes written (0: it was there)."""
    dest = root / rel
    if dest.exists():
        if sha256_file(dest) != sha:
            raise BundleError(f"{dest} exists with other content than its name says: refusing to overwrite it")
        return 0
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp{os.getpid()}")
    if isinstance(data, Path):
        shutil.copyfile(data, tmp)
    else:
        tmp.write_bytes(data)
    if sha256_file(tmp) != sha:  # the source changed while it was copied
        tmp.unlink(missing_ok=True)
        raise BundleError(f"{data} changed while it was copied: nothing imported")
    os.replace(tmp, dest)
    written.append(dest)
    return dest.stat().st_size


def _merge(src: Store, run_ids: Iterable[int], target: Store, files: dict[int, list[_File]], *,
           where: str, max_file_bytes: int | None = None) -> MergeReport:
    """Merge ``run_ids`` of ``src`` (rows, curves, per-state results) and their ``files`` into
    ``target``: one transaction; files are written once the rows are in and before they commit."""
    runs = _run_rows(src, run_ids)
    order = sorted(runs.values(), key=lambda r: (KIND_ORDER[r["kind"]], r["id"]))
    report = MergeReport()
    written: list[Path] = []
    pending: list[tuple[str, bytes | Path, str]] = []
    try:
        with src.session() as ss, target.session() as s:
            exp_ids: dict[str, int] = {}
            for r in order:
                if r["status"] != "finished":
                    raise BundleError(f"run {r['id']} of {where} is {r['status']}: only finished runs are merged")
                if config_hash(r["config"]) != r["config_hash"]:
                    raise BundleError(f"run {r['id']} of {where}: its config does not hash to its config_hash "
                                      "(edited by hand?)")
                cfg, parent = _remapped(r, report.id_map, where)
                h = config_hash(cfg)
                what, mine = _fingerprint(ss, r["id"], r["kind"])
                q = select(Run.id).where(Run.config_hash == h, Run.kind == r["kind"], Run.status == "finished",
                                         Run.seed.is_(None) if r["seed"] is None else Run.seed == r["seed"])
                same = list(s.scalars(q.order_by(Run.id.desc())))
                theirs = {rid: _fingerprint(s, rid, r["kind"])[1] for rid in same}
                match = next((rid for rid, fp in theirs.items() if _close(mine, fp)), None)
                if match is not None:
                    report.id_map[r["id"]] = match
                    report.matched += 1
                    continue
                if same:
                    other = same[0]
                    raise BundleError(
                        f"run {r['id']} of {where} ({r['kind']} {r['name']}) conflicts with run {other} of "
                        f"{target.url}: the same run (config {h[:12]}, seed {r['seed']}) with "
                        f"{_difference(what, mine, theirs[other])}; nothing imported")
                e = r["experiment"]
                if e["key"] not in exp_ids:
                    row = s.scalar(select(Experiment).where(Experiment.key == e["key"]))
                    if row is None:
                        row = Experiment(**e)
                        s.add(row)
                        s.flush()
                    exp_ids[e["key"]] = row.id
                run = Run(**{c: r[c] for c in _RUN_COLUMNS}, experiment_id=exp_ids[e["key"]],
                          parent_run_id=parent, config=cfg, config_hash=h)
                s.add(run)
                s.flush()
                report.id_map[r["id"]] = run.id
                report.added[r["kind"]] = report.added.get(r["kind"], 0) + 1
                for t in _eval_tuples(ss, r["id"]):
                    s.add(EvalResult(run_id=run.id, state_index=t[0], **dict(zip(_EVAL_COLUMNS, t[1:]))))
                points = [{"run_id": run.id, "step": st, "name": n, "value": v} for st, n, v in ss.execute(
                    select(Metric.step, Metric.name, Metric.value).where(Metric.run_id == r["id"])
                    .order_by(Metric.id))]
                if points:
                    s.execute(Metric.__table__.insert(), points)
                for f in files.get(r["id"], []):
                    data, sha, size = f.data()
                    if max_file_bytes is not None and size > max_file_bytes:
                        raise BundleError(f"the {f.kind} of run {r['id']} is {size / 2**20:.1f} MB, over the "
                                          f"{max_file_bytes / 2**20:g} MB a bundle file may have")
                    rel = f"{SHIPPED_DIRS[f.kind]}/{sha}{f.suffix}"
                    s.add(Artifact(run_id=run.id, kind=f.kind, path=rel, sha256=sha, size=size, step=f.step,
                                   created_at=f.created_at or utcnow(), meta=f.meta))
                    pending.append((rel, data, sha))
            s.flush()
            for rel, data, sha in pending:  # the rows are in; the files go in before they commit
                n = _put(target.results_dir, rel, data, sha, written)
                report.files_written += n > 0
                report.bytes_written += n
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return report


# ------------------------------------------------------------------------------------ export
def _horizon(run: dict[str, Any]) -> float | None:
    h = run["config"].get("horizon_s", (run["config"].get("env") or {}).get("eval_horizon_s"))
    return None if h is None else float(h)


def select_runs(store: Store, *, profile: str | None = None, exps: Iterable[str] | None = None,
                run_ids: Iterable[int] | None = None) -> list[int]:
    """The finished runs an export takes, with their finished evaluations and every run they depend on.

    ``run_ids``: these runs. Otherwise every finished expert, rollout and learner of ``profile``
    and of the experiments ``exps`` (all when None), and the baseline controllers' evaluations of
    those experiments at that profile (their ``profile``, or the horizon T of a selected run).
    """
    runs = _run_rows(store)
    exps = None if exps is None else {str(e) for e in exps}
    if run_ids is not None:
        base = set()
        for i in run_ids:
            if i not in runs:
                raise BundleError(f"run {i} is not in {store.url}")
            if runs[i]["status"] != "finished":
                raise BundleError(f"run {i} is {runs[i]['status']}: only finished runs are exported")
            base.add(i)
    else:
        ok = [r for r in runs.values() if r["status"] == "finished"
              and (exps is None or r["experiment"]["key"] in exps)]
        base = {r["id"] for r in ok if r["kind"] != "evaluation" and (profile is None or r["profile"] == profile)}
        horizons = {(runs[i]["experiment"]["key"], _horizon(runs[i])) for i in base}
        base |= {r["id"] for r in ok if r["kind"] == "evaluation" and r["parent_run_id"] is None
                 and (profile is None or r["profile"] == profile
                      or (r["experiment"]["key"], _horizon(r)) in horizons)}
        if not base:
            what = ", ".join(x for x in (f"profile {profile}" if profile else "",
                                         f"experiments {','.join(sorted(exps))}" if exps else "") if x)
            raise BundleError(f"no finished run in {store.url}" + (f" of {what}" if what else ""))
    chosen = set(base)
    chosen |= {r["id"] for r in runs.values() if r["kind"] == "evaluation" and r["status"] == "finished"
               and r["parent_run_id"] in base}
    todo = list(chosen)
    while todo:
        r = runs[todo.pop()]
        for why, ref in [("parent", r["parent_run_id"])] + [(k, r["config"].get(k)) for k in REF_KEYS]:
            if ref is None or ref in chosen:
                continue
            if ref not in runs or runs[ref]["status"] != "finished":
                state = "missing" if ref not in runs else runs[ref]["status"]
                raise BundleError(f"run {r['id']} needs run {ref} ({why}), which is {state}: "
                                  "a bundle holds finished runs only")
            chosen.add(ref)
            todo.append(ref)
    return sorted(chosen)


def is_bundle(path: str | os.PathLike[str]) -> bool:
    p = Path(path) / BUNDLE_FILE
    try:
        return json.loads(p.read_text(encoding="utf-8")).get("format") == BUNDLE_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _verified(store: Store, a: Artifact) -> Path:
    from capctl.store.repo import verified_artifact_path

    try:
        return verified_artifact_path(store, a)
    except CapctlError as exc:
        raise BundleError(f"cannot export run {a.run_id}: {exc}") from None


def _export_files(store: Store, ids: list[int], runs: dict[int, dict[str, Any]],
                  reduce_model: Callable[[dict, Path], bytes]
                  ) -> tuple[dict[int, list[_File]], dict[int, dict[str, list[int]]]]:
    """(files to ship, artifacts left out: {run: {kind: [files, bytes]}}), every source file verified."""
    files: dict[int, list[_File]] = {}
    left: dict[int, dict[str, list[int]]] = {}
    with store.session() as s:
        for i in ids:
            r = runs[i]
            arts = list(s.scalars(select(Artifact).where(Artifact.run_id == i)))
            ship: list[Artifact] = []
            if r["kind"] in ("expert", "learner"):
                a = _handed_on(s, i)
                if a is None:
                    raise BundleError(f"cannot export run {i}: it has no model artifact")
                ship.append(a)
            elif r["kind"] == "evaluation":
                trace = max((a for a in arts if a.kind == "trace"), key=lambda a: a.id, default=None)
                ship += [trace] if trace is not None else []
            for a in arts:
                if a not in ship:
                    k = left.setdefault(i, {}).setdefault(a.kind, [0, 0])
                    k[0] += 1
                    k[1] += int(a.size)
            out = []
            for a in ship:
                path = _verified(store, a)
                meta = dict(a.meta or {})
                suffix = PurePosixPath(a.path).suffix
                if a.kind == "model" and meta.get("format") is None:  # an SB3 zip: its weights-only policy
                    meta.update(format=_slim_format(), source_sha256=a.sha256, source_size=int(a.size),
                                source_path=a.path)
                    out.append(_File("model", a.step, meta, a.created_at, ".pt",
                                     produce=lambda cfg=r["config"], p=path: reduce_model(cfg, p)))
                else:  # already weights-only (a bundle's model, a BC policy) or a trace: as it is
                    out.append(_File(a.kind, a.step, meta or None, a.created_at, suffix, source=path,
                                     sha256=a.sha256))
            files[i] = out
    return files, left


def _slim_format() -> str:
    from capctl.agents.slim import FORMAT

    return FORMAT


def _default_reduce(cfg: dict[str, Any], path: Path) -> bytes:
    from capctl.agents import slim

    return slim.reduce_model_file(slim.algo_spec(cfg["algo"]), path)


def _sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


def _compact(store: Store) -> None:
    """Fold the WAL into the file and drop free pages (the file git stores is the whole database)."""
    with store.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
        c.execute(text("VACUUM"))
        c.execute(text("PRAGMA wal_checkpoint(TRUNCATE)"))
    store.dispose()


def export_bundle(store: Store, out: str | os.PathLike[str], *, profile: str | None = None,
                  exps: Iterable[str] | None = None, run_ids: Iterable[int] | None = None,
                  reduce_model: Callable[[dict, Path], bytes] | None = None) -> ExportReport:
    """Write the runs :func:`select_runs` picks into the bundle ``out`` (created, or extended when
    it is one already). ``reduce_model(run config, zip path) -> bytes``: an SB3 zip's weights-only
    file (default :func:`capctl.agents.slim.reduce_model_file`)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BundleError(f"{out} is a file, not a bundle directory")
    if out.is_dir() and any(out.iterdir()) and not is_bundle(out):
        raise BundleError(f"{out} is not empty and not a capctl bundle (no {BUNDLE_FILE}): "
                          "export into a new or empty directory, or into a bundle")
    if out.is_dir() and (out / DB_FILE).resolve() == Path(store.url.removeprefix("sqlite:///")).resolve():
        raise BundleError(f"{out} is the database being exported")
    ids = select_runs(store, profile=profile, exps=exps, run_ids=run_ids)
    runs = _run_rows(store, ids)
    files, left = _export_files(store, ids, runs, reduce_model or _default_reduce)
    fresh = not out.exists() or not any(out.iterdir())
    out.mkdir(parents=True, exist_ok=True)
    target = Store(_sqlite_url(out / DB_FILE), results_dir=out)
    try:
        report = _merge(store, ids, target, files, where=store.url, max_file_bytes=MAX_FILE_BYTES)
    except BaseException:
        target.dispose()
        if fresh:  # leave no half bundle behind (a directory holding a database but no bundle.json)
            for p in out.iterdir():
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        raise
    _compact(target)
    left_by_bundle_id = {report.id_map[i]: v for i, v in left.items()}
    summary = _write_manifest(out, left_by_bundle_id)
    gi = out / ".gitignore"
    if not gi.exists():
        gi.write_text("# SQLite's transient files while the bundle is open\ncapctl.db-wal\ncapctl.db-shm\n",
                      encoding="utf-8")
    tally: dict[str, list[int]] = {}
    for v in left.values():
        for k, (n, b) in v.items():
            t = tally.setdefault(k, [0, 0])
            t[0] += n
            t[1] += b
    return ExportReport(merge=report, out=out, left_out=tally, **summary)


def _write_manifest(out: Path, left: dict[int, dict[str, list[int]]]) -> dict[str, Any]:
    """``bundle.json``: the format, totals, and one line per run (readable as a git diff)."""
    old: dict[int, dict] = {}
    try:
        old = {int(r["id"]): r for r in json.loads((out / BUNDLE_FILE).read_text(encoding="utf-8"))["runs"]}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    st = Store(_sqlite_url(out / DB_FILE), results_dir=out, create=False)
    try:
        runs = _run_rows(st)
        with st.session() as s:
            arts = list(s.execute(select(Artifact.run_id, Artifact.path, Artifact.size)))
    finally:
        st.dispose()
    by_run: dict[int, list[str]] = {}
    for rid, path, _ in arts:
        by_run.setdefault(rid, []).append(path)
    sizes = {path: int(size) for _, path, size in arts}
    lines = []
    kinds: dict[str, int] = {}
    for rid in sorted(runs):
        r = runs[rid]
        kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
        lo = left.get(rid, old.get(rid, {}).get("left_out", {}))
        lines.append({"id": rid, "kind": r["kind"], "experiment": r["experiment"]["key"], "name": r["name"],
                      "profile": r["profile"], "seed": r["seed"], "config_hash": r["config_hash"],
                      "files": sorted(by_run.get(rid, [])), "left_out": lo})
    db_bytes = (out / DB_FILE).stat().st_size
    head = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "schema_version": SCHEMA_VERSION,
            "capctl_version": _version(), "updated_at": utcnow().isoformat(timespec="seconds"),
            "runs_by_kind": dict(sorted(kinds.items())), "files": len(sizes), "file_bytes": sum(sizes.values()),
            "db_bytes": db_bytes, "largest_file_bytes": max([db_bytes, *sizes.values()]),
            "max_file_bytes": MAX_FILE_BYTES,
            "left_out": "checkpoints, replay buffers, discriminators, selection candidates, final weights "
                        "and rollout trajectories (capctl rollout remakes them from the shipped expert); "
                        "per run: kind -> [files, bytes]"}
    body = json.dumps(head, indent=2)[:-2]
    body += ',\n  "runs": [\n' + ",\n".join("    " + json.dumps(x) for x in lines) + "\n  ]\n}\n"
    tmp = out / f".{BUNDLE_FILE}.tmp"
    tmp.write_text(body, encoding="utf-8")
    os.replace(tmp, out / BUNDLE_FILE)
    return {"runs": head["runs_by_kind"], "files": head["files"], "file_bytes": head["file_bytes"],
            "db_bytes": db_bytes, "largest_file": head["largest_file_bytes"]}


def _version() -> str:
    from capctl import __version__

    return __version__


# ------------------------------------------------------------------------------------ import
def _bundle_files(src: Store, d: Path) -> dict[int, list[_File]]:
    """Every artifact of the bundle, each file checked against its sha256 (before any row is written)."""
    files: dict[int, list[_File]] = {}
    root = d.resolve()
    with src.session() as s:
        for a in s.scalars(select(Artifact).order_by(Artifact.id)):
            rel = PurePosixPath(a.path)
            if a.kind not in SHIPPED_DIRS:
                raise BundleError(f"{d} is not a capctl bundle: it holds a {a.kind} artifact ({a.path}); "
                                  f"bundles ship {', '.join(sorted(SHIPPED_DIRS))} files only")
            if a.kind == "model" and (a.meta or {}).get("format") != _slim_format():
                raise BundleError(f"{d}: the model of run {a.run_id} ({a.path}) is not a weights-only file: "
                                  "refusing to load it")
            p = (d / rel).resolve()
            if rel.is_absolute() or ".." in rel.parts or not p.is_relative_to(root):
                raise BundleError(f"{d}: artifact path {a.path!r} is outside the bundle")
            if not p.is_file():
                raise BundleError(f"{d} is incomplete: {a.path} (run {a.run_id}) is missing; nothing imported")
            digest = sha256_file(p)
            if digest != a.sha256:
                raise BundleError(f"{d}: {a.path} (run {a.run_id}) changed since it was exported (sha256 "
                                  f"{digest[:12]}... != {a.sha256[:12]}...); nothing imported")
            files.setdefault(a.run_id, []).append(
                _File(a.kind, a.step, a.meta, a.created_at, rel.suffix, source=p, sha256=a.sha256))
    return files


def open_bundle(bundle_dir: str | os.PathLike[str]) -> Store:
    """The bundle's database (a UserError, one line, when ``bundle_dir`` is not a bundle)."""
    d = Path(bundle_dir)
    if not d.exists():
        raise BundleError(f"no such bundle directory: {d}")
    if not d.is_dir():
        raise BundleError(f"{d} is a file, not a bundle directory")
    if not is_bundle(d):
        raise BundleError(f"{d} is not a capctl bundle (no {BUNDLE_FILE} of format {BUNDLE_FORMAT})")
    if not (d / DB_FILE).is_file():
        raise BundleError(f"{d} is not a complete capctl bundle: {DB_FILE} is missing")
    return Store(_sqlite_url(d / DB_FILE), results_dir=d, create=False)


def import_bundle(target: Store, bundle_dir: str | os.PathLike[str]) -> MergeReport:
    """Merge the bundle ``bundle_dir`` into ``target``; its files go to ``target.results_dir``."""
    d = Path(bundle_dir)
    src = open_bundle(d)
    try:
        files = _bundle_files(src, d)
        with src.session() as s:
            ids = list(s.scalars(select(Run.id)))
        return _merge(src, ids, target, files, where=f"bundle {d}")
    finally:
        src.dispose()


# ------------------------------------------------------------------------------------ re-evaluation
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
