"""The shipped results bundle (results/quick/) reproduces: what it says was measured is what its
models do.

The bundle's evaluations ran over T = 2500 s or 5000 s, too long for the default suite. A
deterministic policy from the same six initial states traces the same alpha(t), so the test
imports the bundle into a scratch database, re-evaluates one shipped expert (and a learner, when
the bundle has one) over the first ``HORIZON_S`` seconds and compares that trace with the first
``HORIZON_S`` seconds of the stored one. ``-m slow`` re-evaluates over the full T and compares
the stored per-state metrics (``capctl evaluate --run ID --force``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from capctl import pipeline
from capctl.cli import app
from capctl.store import repo
from capctl.store.db import Store

REPO_ROOT = Path(__file__).resolve().parents[1]
BUNDLE = Path(os.environ.get("CAPCTL_SHIPPED_BUNDLE", REPO_ROOT / "results" / "quick"))  # another, to try
HORIZON_S = 60.0

pytestmark = [pytest.mark.usefixtures("repo_cwd"),
              pytest.mark.skipif(not (BUNDLE / "bundle.json").exists(), reason="no shipped bundle yet")]


def _shipped(kind: str) -> list[dict]:
    manifest = json.loads((BUNDLE / "bundle.json").read_text(encoding="utf-8"))
    return [r for r in manifest["runs"] if r["kind"] == kind]


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> Store:
    results = tmp_path_factory.mktemp("scratch")
    r = CliRunner().invoke(app, ["--results", str(results), "import", str(BUNDLE)])
    assert r.exit_code == 0, r.output
    st = Store(f"sqlite:///{results / 'capctl.db'}", results)
    yield st
    st.dispose()


def _evaluated(st: Store, kind: str) -> list[tuple[object, object]]:
    """(run, its newest finished evaluation of the handed-on model with a trace) per run of this kind."""
    out = []
    evals = [repo.get_run(st, e.id) for e in repo.list_runs(st, kind="evaluation") if e.status == "finished"]
    for run in repo.list_runs(st, kind=kind):
        evs = [e for e in evals if e.parent_run_id == run.id and "policy_step" not in e.config
               and any(a.kind == "trace" for a in e.artifacts)]
        if run.status == "finished" and evs:
            out.append((run, evs[-1]))
    return out


def _trace(st: Store, ev) -> tuple[np.ndarray, np.ndarray]:
    art = next(a for a in ev.artifacts if a.kind == "trace")
    with np.load(repo.verified_artifact_path(st, art)) as z:
        return z["time_s"], z["alpha_deg"]


@pytest.mark.parametrize("kind", ["expert", "learner"])
def test_a_shipped_model_retraces_its_stored_evaluation(imported, matrix, kind):
    pairs = _evaluated(imported, kind)
    if not pairs:
        assert not _shipped(kind) or kind == "learner", f"the bundle ships {kind} runs but none evaluated"
        pytest.skip(f"the bundle has no evaluated {kind} yet")
    run, ev = pairs[0]
    t_stored, a_stored = _trace(imported, ev)
    h = min(HORIZON_S, float(ev.config["horizon_s"]))
    out = pipeline.evaluate(imported, matrix, run_id=run.id, horizon_s=h, force=True)
    assert not out.reused
    with np.load(out.trace_path) as z:
        t_new, a_new = z["time_s"], z["alpha_deg"]
    n = len(t_new)
    np.testing.assert_array_equal(t_new, t_stored[:n])
    np.testing.assert_allclose(a_new, a_stored[:, :n], atol=1e-4)  # the stored trace is float32


@pytest.mark.slow
def test_every_shipped_expert_reproduces_its_metrics_over_t(imported, matrix):
    for run, ev in _evaluated(imported, "expert"):
        stored = {r.state_index: r for r in ev.evaluations}
        out = pipeline.evaluate(imported, matrix, run_id=run.id, force=True)
        for row in out.per_state:
            old = stored[row["state_index"]]
            for k in ("rms_deg", "duty_cycle", "max_deg", "min_deg"):
                assert row[k] == pytest.approx(getattr(old, k), abs=1e-9), (run.id, k)
