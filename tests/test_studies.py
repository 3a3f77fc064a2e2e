"""The studies that read the shipped bundle agree with what it stores (studies/ is not a package:
each is run as its users run it, a script from the repository root)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from capctl.store import queries
from capctl.store.db import Store, default_db_url

REPO_ROOT = Path(__file__).resolve().parents[1]
BUNDLE = REPO_ROOT / "results" / "quick"

pytestmark = pytest.mark.skipif(not (BUNDLE / "bundle.json").exists(), reason="no shipped bundle yet")


def test_trace_motion_counts_the_duty_the_evaluation_stored():
    manifest = json.loads((BUNDLE / "bundle.json").read_text(encoding="utf-8"))
    evs = [r["id"] for r in manifest["runs"]
           if r["kind"] == "evaluation" and any(f.startswith("traces/") for f in r["files"])]
    assert evs
    out = subprocess.run([sys.executable, "studies/trace_motion.py", "--results", str(BUNDLE),
                          "--run", ",".join(map(str, evs))], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [ln.split("|")[1:-1] for ln in out.stdout.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    st = Store(default_db_url(BUNDLE), results_dir=BUNDLE, create=False)
    try:
        stored = [r["duty_cycle"] for ev in evs for r in queries.eval_rows(st, ev)]
    finally:
        st.dispose()
    assert len(rows) == len(stored) == 6 * len(evs)
    assert [float(r[4]) for r in rows] == pytest.approx(stored, abs=5e-4)
    for r in rows:  # a state that never entered the beam has no entry time, one that did has one
        assert (r[5].strip() == "nan") == (r[6].strip() == "0")
    assert any(r[6].strip() == "0" for r in rows) and any(float(r[4]) > 0.99 for r in rows)
