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


def test_a_new_report_removes_what_the_last_one_wrote_and_it_does_not(tmp_path):
    """A figure whose name changed (its group grew) does not linger beside the new one; a file the
    report never wrote is left alone."""
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    m = load_matrix(ROOT / "experiments.toml")
    out = tmp_path / "report"
    try:
        site.write_all(st, m, out, None)
        listed = (out / site.MANIFEST).read_text().split("\n")[2:]
        assert "index.md" in listed and "tables/table2.csv" in listed
        old, mine = out / "figures" / "curves_old_group.png", out / "figures" / "my_notes.png"
        old.write_bytes(b"x")
        mine.write_bytes(b"y")
        with (out / site.MANIFEST).open("a") as f:
            f.write("figures/curves_old_group.png\n../../outside.txt\n")
        (tmp_path / "outside.txt").write_text("keep")
        site.write_all(st, m, out, None)
    finally:
        st.dispose()
    assert not old.exists() and mine.exists() and (tmp_path / "outside.txt").exists()
    assert (out / "index.md").exists() and (out / "tables" / "table2.csv").exists()
    assert "figures/curves_old_group.png" not in (out / site.MANIFEST).read_text()
