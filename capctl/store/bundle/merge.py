"""Merging runs of one database into another, matched by identity (see :mod:`capctl.store.bundle`):
rows, curves and per-state results in one transaction, files written before it commits."""

from __future__ import annotations

import copy
import os
import re
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from sqlalchemy import select

from capctl.store.bundle.rows import (
    _EVAL_COLUMNS,
    _RUN_COLUMNS,
    KIND_ORDER,
    REF_KEYS,
    SHIPPED_DIRS,
    BundleError,
    MergeReport,
    _close,
    _difference,
    _eval_tuples,
    _File,
    _fingerprint,
    _run_rows,
)
from capctl.store.db import Store, utcnow
from capctl.store.models import Artifact, EvalResult, Experiment, Metric, Run
from capctl.store.repo import config_hash, sha256_file

# the part of a run's name that capctl makes from the id of the run it was made from (the config key
# that holds that id, the text before the id in the name)
_NAME_REFS = {"evaluation": ("policy_run", "__eval__run"), "rollout": ("expert_run", "__rollout__expert")}


def _renamed(run: dict[str, Any], cfg: dict[str, Any]) -> str:
    """The run's name with the id in it (``exp01__eval__run7``, ``exp01__rollout__expert3__seed0``)
    that of the run it was made from *in the target* (``cfg``: the config remapped there), so that
    a name never names another run; a name of any other form is kept as it is."""
    key, token = _NAME_REFS.get(run["kind"], (None, None))
    if key is None or cfg.get(key) is None:
        return run["name"]
    return re.sub(re.escape(token) + r"\d+", f"{token}{cfg[key]}", run["name"], count=1)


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


def _cpus(mine: dict[str, Any], theirs: Run) -> str:
    """``, run A made on CPU X, run B on CPU Y`` when the two runs recorded different CPUs: the same
    code and packages differ in the last digits across CPUs (docs/bundles.md, "Another CPU")."""
    a, b = (mine.get("versions") or {}).get("cpu"), (theirs.versions or {}).get("cpu")
    if not (a and b and a != b):
        return ""
    return f", run {mine['id']} made on {a}, run {theirs.id} on {b} (docs/bundles.md, 'Another CPU')"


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
                        f"{_difference(what, mine, theirs[other])}{_cpus(r, s.get(Run, other))}; nothing imported")
                e = r["experiment"]
                if e["key"] not in exp_ids:
                    row = s.scalar(select(Experiment).where(Experiment.key == e["key"]))
                    if row is None:
                        row = Experiment(**e)
                        s.add(row)
                        s.flush()
                    exp_ids[e["key"]] = row.id
                cols = {**{c: r[c] for c in _RUN_COLUMNS}, "name": _renamed(r, cfg)}
                run = Run(**cols, experiment_id=exp_ids[e["key"]],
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
