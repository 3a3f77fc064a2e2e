"""Exporting finished runs into a bundle: which runs (:func:`select_runs`), their shipped files
(weights-only models, traces), the merge into the bundle's database and its ``bundle.json``."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path, PurePosixPath
from typing import Any

from sqlalchemy import select, text

from capctl.errors import CapctlError
from capctl.store.bundle.merge import _merge
from capctl.store.bundle.rows import (
    BUNDLE_FILE,
    BUNDLE_FORMAT,
    BUNDLE_VERSION,
    DB_FILE,
    MAX_FILE_BYTES,
    REF_KEYS,
    BundleError,
    ExportReport,
    _File,
    _handed_on,
    _run_rows,
    _slim_format,
    _sqlite_url,
    is_bundle,
)
from capctl.store.db import Store, utcnow
from capctl.store.jobs import done_run_ids
from capctl.store.models import SCHEMA_VERSION, Artifact


def _horizon(run: dict[str, Any]) -> float | None:
    h = run["config"].get("horizon_s", (run["config"].get("env") or {}).get("eval_horizon_s"))
    return None if h is None else float(h)


def select_runs(store: Store, *, profile: str | None = None, exps: Iterable[str] | None = None,
                run_ids: Iterable[int] | None = None, queued: bool = False) -> list[int]:
    """The finished runs an export takes, with their finished evaluations and every run they depend on.

    ``run_ids``: these runs. Otherwise every finished expert, rollout and learner of ``profile``
    and of the experiments ``exps`` (all when None), and the baseline controllers' evaluations of
    those experiments at that profile (their ``profile``, or the horizon T of a selected run);
    ``queued``: of those, only the runs the queue's done jobs made (``jobs.done_run_ids``: a
    campaign's, not the checks and trials trained beside it in the same database).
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
        pool = list(runs.values())
        if queued:
            made = done_run_ids(store)
            pool = [r for r in pool if r["id"] in made]
        ok = [r for r in pool if r["status"] == "finished"
              and (exps is None or r["experiment"]["key"] in exps)]
        base = {r["id"] for r in ok if r["kind"] != "evaluation" and (profile is None or r["profile"] == profile)}
        horizons = {(runs[i]["experiment"]["key"], _horizon(runs[i])) for i in base}
        base |= {r["id"] for r in ok if r["kind"] == "evaluation" and r["parent_run_id"] is None
                 and (profile is None or r["profile"] == profile
                      or (r["experiment"]["key"], _horizon(r)) in horizons)}
        if not base:
            what = ", ".join(x for x in (f"profile {profile}" if profile else "",
                                         f"experiments {','.join(sorted(exps))}" if exps else "") if x)
            raise BundleError(f"no finished run{' made by the queue' if queued else ''} in {store.url}"
                              + (f" of {what}" if what else ""))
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


def _default_reduce(cfg: dict[str, Any], path: Path) -> bytes:
    from capctl.agents import slim

    return slim.reduce_model_file(slim.algo_spec(cfg["algo"]), path)


def _compact(store: Store) -> None:
    """Fold the WAL into the file and drop free pages (the file git stores is the whole database)."""
    with store.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
        c.execute(text("VACUUM"))
        c.execute(text("PRAGMA wal_checkpoint(TRUNCATE)"))
    store.dispose()


def export_bundle(store: Store, out: str | os.PathLike[str], *, profile: str | None = None,
                  exps: Iterable[str] | None = None, run_ids: Iterable[int] | None = None, queued: bool = False,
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
    ids = select_runs(store, profile=profile, exps=exps, run_ids=run_ids, queued=queued)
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
    if fresh or report.n_added:  # an export that adds nothing leaves the bundle's bytes as they were
        _compact(target)
    else:
        target.dispose()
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
    def render(updated_at: str) -> str:
        body = json.dumps({**head, "updated_at": updated_at}, indent=2)[:-2]
        return body + ',\n  "runs": [\n' + ",\n".join("    " + json.dumps(x) for x in lines) + "\n  ]\n}\n"

    try:
        before = (out / BUNDLE_FILE).read_text(encoding="utf-8")
        unchanged = before == render(json.loads(before)["updated_at"])  # only its time would change
    except (OSError, ValueError, KeyError, TypeError):
        unchanged = False
    if not unchanged:
        tmp = out / f".{BUNDLE_FILE}.tmp"
        tmp.write_text(render(head["updated_at"]), encoding="utf-8")
        os.replace(tmp, out / BUNDLE_FILE)
    return {"runs": head["runs_by_kind"], "files": head["files"], "file_bytes": head["file_bytes"],
            "db_bytes": db_bytes, "largest_file": head["largest_file_bytes"]}


def _version() -> str:
    from capctl import __version__

    return __version__
