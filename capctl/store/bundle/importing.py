"""Importing a bundle into any results database: every file checked against its sha256 before any
row is written, then the merge (:mod:`capctl.store.bundle.merge`)."""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

from sqlalchemy import select

from capctl.store.bundle.merge import _merge
from capctl.store.bundle.rows import (
    BUNDLE_FILE,
    BUNDLE_FORMAT,
    DB_FILE,
    SHIPPED_DIRS,
    BundleError,
    MergeReport,
    _File,
    _slim_format,
    _sqlite_url,
    is_bundle,
)
from capctl.store.db import Store
from capctl.store.models import Artifact, Run
from capctl.store.repo import sha256_file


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
