"""The design card's workflow, typed as the card has it: train expert, rollout, imitate, report."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capctl.cli import app
from capctl.report import tables
from capctl.store.db import Store

pytestmark = pytest.mark.usefixtures("repo_cwd")
ROOT = Path(__file__).resolve().parents[1]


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


# ------------------------------------------------------------------ one results database wherever you stand
def _project(tmp_path: Path) -> Path:
    """A copy of the repository's matrix (and its model) in a project directory of its own."""
    proj = tmp_path / "proj"
    proj.mkdir()
    shutil.copy(ROOT / "experiments.toml", proj / "experiments.toml")
    shutil.copytree(ROOT / "models", proj / "models")
    return proj


def _capctl(cwd: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    """``capctl ARGS`` as a user types it in ``cwd`` (no --results, --db or CAPCTL_RESULTS/DB of the caller)."""
    base = {k: v for k, v in os.environ.items() if k not in ("CAPCTL_RESULTS", "CAPCTL_DB", "CAPCTL_EXPERIMENTS")}
    base["PYTHONPATH"] = str(ROOT) + os.pathsep + base.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "capctl", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={**base, "COLUMNS": "200", **env})


def _tree(d: Path) -> set[Path]:
    return {p.relative_to(d) for p in d.rglob("*")}


@pytest.mark.parametrize("cmd", [["runs"], ["runs", "show", "1"], ["report", "--baseline"], ["status"],
                                 ["plot", "trace", "--run", "1"], ["export", "--out", "bundle"]])
def test_a_read_only_command_creates_no_database_and_says_where_it_looked(tmp_path, cmd):
    proj = _project(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    before = _tree(tmp_path)
    r = _capctl(elsewhere, *cmd, CAPCTL_EXPERIMENTS=str(proj / "experiments.toml"))
    assert r.returncode == 2, r
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"no results database at {proj / 'results' / 'capctl.db'}" in err, err
    assert f"next to {proj / 'experiments.toml'}" in err and "--results DIR, --db URL or CAPCTL_DB" in err, err
    assert _tree(tmp_path) == before  # nothing created, here or there


def test_every_command_uses_the_database_next_to_the_matrix_wherever_it_is_typed(tmp_path):
    proj = _project(tmp_path)
    a, b = tmp_path / "a", proj / "sub"
    a.mkdir()
    b.mkdir()
    toml = {"CAPCTL_EXPERIMENTS": str(proj / "experiments.toml")}
    db = proj / "results" / "capctl.db"
    first = _capctl(a, "evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot", **toml)
    assert first.returncode == 0, first
    assert db.exists() and not (a / "results").exists()
    assert [ln for ln in first.stderr.splitlines() if "results database" in ln] == [f"new results database: {db}"]
    # from another directory (the matrix found through CAPCTL_EXPERIMENTS) and from the project's own root
    # (found as ./experiments.toml), the same database, and no new one is announced
    for cwd, env, shown in ((b, toml, str(db)), (proj, {}, "sqlite:///results/capctl.db")):
        r = _capctl(cwd, "runs", **env)
        assert r.returncode == 0 and shown in r.stdout and "eval pd" in r.stdout, r
    again = _capctl(b, "evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot", **toml)
    assert again.returncode == 0 and "new results database" not in again.stderr, again
    assert not (b / "results").exists()
    # --results and CAPCTL_RESULTS still choose another directory (a new database, announced)
    other = tmp_path / "other"
    r = _capctl(a, "--results", str(other), "evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke",
                "--no-plot", **toml)
    assert r.returncode == 0 and f"new results database: {other / 'capctl.db'}" in r.stderr, r
    r = _capctl(a, "runs", CAPCTL_RESULTS=str(other), **toml)
    assert r.returncode == 0 and str(other / "capctl.db") in r.stdout, r


def test_from_the_repository_root_the_default_is_results_as_before(monkeypatch):
    from capctl.cli.app import results_dir, state

    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(state, "results", None)
    monkeypatch.setattr(state, "experiments", None)
    assert results_dir() == Path("results")
    monkeypatch.chdir(ROOT / "capctl")  # below the root: the root's results/, absolute
    assert results_dir() == ROOT / "results"
