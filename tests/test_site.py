"""The report directory (``capctl report --all``) from the library alone: ``capctl.report.site``.

A real (empty) SQLite store and the real matrix: every table is written, every missing run listed
with its commands, each command rewritten by the caller's ``localize`` (the CLI's global options).
"""

from __future__ import annotations

import re
from pathlib import Path

from capctl.config import load_matrix
from capctl.report import site
from capctl.store.db import Store

ROOT = Path(__file__).resolve().parents[1]


def _commands(text: str) -> list[str]:
    return re.findall(r"`(capctl [^`]*)`", text)


def test_write_all_without_the_cli(tmp_path):
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    m = load_matrix(ROOT / "experiments.toml")
    out = tmp_path / "report"
    try:
        index = site.write_all(st, m, out, None, localize=lambda c: c.replace("capctl ", "capctl --db X ", 1))
    finally:
        st.dispose()
    assert index == out / "index.md"
    names = {p.name for p in (out / "tables").iterdir()}
    assert {"table1.md", "table1.csv", "table2.md", "baseline.csv", "ablation-algo.md"} <= names
    text, missing = index.read_text(), (out / "missing.md").read_text()
    assert "_No figure yet" in text and "(missing.md#table2)" in text
    cmds = _commands(text) + _commands(missing)
    assert cmds and all(c.startswith("capctl --db X ") for c in cmds), [c for c in cmds if "--db X" not in c]
    assert "`capctl --db X queue --missing --table 2 --profile quick` queues them" in text
    assert "capctl --db X train expert --exp 1 --profile quick" in missing


def test_missing_summary_without_a_queue_that_takes_missing():
    """A queue without ``--missing``: the experiments to queue, as ``--exp`` ranges, then ``capctl run``."""
    from capctl.report.tables import Missing

    lacking = [Missing(k, "expert", "no run", ()) for k in ("2", "3", "4", "11:1e-2")]
    line = site.missing_summary(lacking, {"--table": "3"}, "smoke", queue_options=set())
    assert line == ("4 runs missing: `capctl report --table 3 --profile smoke --missing` lists them, "
                    "`capctl queue --exp 2-4,11:1e-2 --profile smoke` then `capctl run` makes them")
    assert site.exp_spec(["1", "2", "5", "6", "7"]) == "1,2,5-7"
