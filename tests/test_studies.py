"""The studies that read the shipped bundle agree with what it stores (studies/ is not a package:
each is run as its users run it, a script from the repository root)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from capctl.store import queries, repo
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


def test_rank_rule_re_ranks_each_runs_scores_into_the_step_it_handed_on():
    """``studies/rank_rule.py`` on the bundle: its duty-first pick, re-derived from each selecting run's
    stored validation scores, is the step the run handed on (``select/selected_step``), for every
    selecting run; the RMS-first pick has the lowest validation RMS of the run's scores."""
    out = subprocess.run([sys.executable, "studies/rank_rule.py", "--results", str(BUNDLE)], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [[c.strip() for c in ln.split("|")[1:-1]] for ln in out.stdout.splitlines()
            if ln.startswith("| ") and ln[2].isdigit()]
    st = Store(default_db_url(BUNDLE), results_dir=BUNDLE, create=False)
    try:
        selected = {int(r.id): r for r in repo.list_runs(st) if (r.config.get("selection") or {}).get("rule")}
        assert rows and {int(r[0]) for r in rows} == set(selected)
        for r in rows:
            handed = [v for step, name, v in repo.metrics_of(st, int(r[0])) if name == "select/selected_step"]
            assert int(r[4].split(" ")[0].replace(",", "")) == int(handed[-1]), r
            rms = [v for _, name, v in repo.metrics_of(st, int(r[0])) if name.endswith("/rms_deg")
                   and name.startswith("val_")]
            assert float(r[5].split(", ")[1].rstrip(")")) == pytest.approx(min(rms), abs=5e-3), r
    finally:
        st.dispose()


def test_campaign_cost_counts_every_run_once_and_marks_the_group_sizes_it_infers():
    """``studies/campaign_cost.py`` on the bundle: its phase table counts each of the bundle's runs
    once, and its rates table gives a run's process size as the run recorded it (``clock/peers``)
    where it did, and marks "(inferred)" every size above one that it read from checkpoint times."""
    out = subprocess.run([sys.executable, "studies/campaign_cost.py", "--results", str(BUNDLE)], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    cells = [[c.strip() for c in ln.split("|")[1:-1]] for ln in out.stdout.splitlines() if ln.startswith("| ")]
    totals = [c for c in cells if c[1] == "**all**"]
    rates = [c for c in cells if len(c) == 6 and c[0] in ("expert", "learner")]
    st = Store(default_db_url(BUNDLE), results_dir=BUNDLE, create=False)
    try:
        runs = repo.list_runs(st)
        recorded = {}  # (kind, trainer, most peers) -> runs that recorded it
        for r in runs:
            if r.kind in ("expert", "learner"):
                peers = queries.metric_series(st, r.id, queries.CLOCK_PEERS)[1]
                if len(peers) and max(peers) > 1:
                    key = (r.kind, r.config.get("trainer", "sb3"), str(int(max(peers))))
                    recorded[key] = recorded.get(key, 0) + 1
    finally:
        st.dispose()
    assert totals and sum(int(c[2]) for c in totals) == len(runs)
    shown = {(c[0], c[1], c[2]): int(c[3]) for c in rates if c[2] != "1" and not c[2].endswith("(inferred)")}
    assert shown == recorded and recorded
    assert all(c[2] == "1" or c[2].split(" ")[0].isdigit() for c in rates)
