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

The parts: :mod:`~capctl.store.bundle.rows` (names, limits, reports, rows as values, results
compared), :mod:`~capctl.store.bundle.merge` (runs merged by identity),
:mod:`~capctl.store.bundle.export`, :mod:`~capctl.store.bundle.importing`,
:mod:`~capctl.store.bundle.compare` (a re-evaluation against the stored one);
``capctl.store.bundle.X`` re-exports their public names.
"""

from capctl.store.bundle.compare import compare_with_stored
from capctl.store.bundle.export import export_bundle, select_runs
from capctl.store.bundle.importing import import_bundle, open_bundle
from capctl.store.bundle.rows import (
    BUNDLE_FILE,
    BUNDLE_FORMAT,
    BUNDLE_VERSION,
    DB_FILE,
    KIND_ORDER,
    MAX_FILE_BYTES,
    REF_KEYS,
    RESULT_TOLERANCE,
    SHIPPED_DIRS,
    BundleError,
    ExportReport,
    MergeReport,
    is_bundle,
)

__all__ = ["BundleError", "ExportReport", "MergeReport", "export_bundle", "import_bundle", "select_runs",
           "is_bundle", "compare_with_stored", "open_bundle", "BUNDLE_FILE", "BUNDLE_FORMAT", "BUNDLE_VERSION",
           "DB_FILE", "KIND_ORDER", "MAX_FILE_BYTES", "REF_KEYS", "RESULT_TOLERANCE", "SHIPPED_DIRS"]
