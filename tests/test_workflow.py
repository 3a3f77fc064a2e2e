"""The design card's workflow, typed as the card has it: train expert, rollout, imitate, report."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from capctl.cli import app
from capctl.report import tables
from capctl.store.db import Store

pytestmark = pytest.mark.usefixtures("repo_cwd")


def test_the_cards_sequence_makes_a_complete_table_row(tmp_path, matrix):
    results = tmp_path / "results"

    def cli(*args: str):
        r = CliRunner().invoke(app, ["--results", str(results), *args])
        assert r.exit_code == 0, f"capctl {' '.join(args)}:\n{r.output}"
        return r.output

    out = cli("train", "expert", "--exp", "2", "--profile", "smoke")
    assert "evaluation run 2:" in out  # train expert evaluated what it hands on, as imitate does
    cli("rollout", "--exp", "2")
    cli("imitate", "--exp", "2", "--profile", "smoke")
    table = cli("report", "--table", "4", "--profile", "smoke")
    assert "learner" in table and "expert" in table

    st = Store(f"sqlite:///{results / 'capctl.db'}", results)
    df = tables.paper_table(st, matrix, 4, profile="smoke")
    rows = df[df["exp"] == "2"]
    assert sorted(rows["row"]) == ["expert", "learner"], df.to_string()
    assert not [m for m in df.attrs["missing"] if m.exp == "2"], df.attrs["missing"]
    st.dispose()


def test_no_evaluate_skips_the_evaluation(tmp_path):
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(results), "train", "expert", "--exp", "1", "--profile", "smoke",
                                 "--no-evaluate"])
    assert r.exit_code == 0, r.output
    assert "evaluation run" not in r.output and "capctl evaluate --run 1" in r.output
