"""The design card's workflow, typed as the card has it: train expert, rollout, imitate, report."""

from __future__ import annotations

import os
import shlex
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
    hint = _next(cli("rollout", "--exp", "2"))
    # the card's next command, with this command's --results and the expert's profile; run as printed
    assert hint == f"capctl --results {results} imitate --exp 2 --profile smoke"
    im = _run_hint(hint)
    assert im.exit_code == 0, im.output
    table = cli("report", "--table", "4", "--profile", "smoke")
    assert "learner" in table and "expert" in table

    st = Store(f"sqlite:///{results / 'capctl.db'}", results)
    df = tables.paper_table(st, matrix, 4, profile="smoke")
    rows = df[df["exp"] == "2"]
    assert sorted(rows["row"]) == ["expert", "learner"], df.to_string()
    assert not [m for m in df.attrs["missing"] if m.exp == "2"], df.attrs["missing"]
    st.dispose()


def _next(output: str) -> str:
    """The one ``next:`` hint of a command's output (its command, as printed)."""
    hints = [ln.split("next:", 1)[1].strip() for ln in output.splitlines() if ln.startswith("next:")]
    assert len(hints) == 1, output
    return hints[0]


def _run_hint(hint: str):
    """A printed ``capctl ...`` hint, executed verbatim (split as a shell would)."""
    argv = shlex.split(hint)
    assert argv[0] == "capctl", hint
    return CliRunner().invoke(app, argv[1:])


def test_no_evaluate_skips_the_evaluation(tmp_path):
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(results), "train", "expert", "--exp", "1", "--profile", "smoke",
                                 "--no-evaluate"])
    assert r.exit_code == 0, r.output
    assert "evaluation run" not in r.output
    hint = r.output.split("Evaluate it with: ", 1)[1].splitlines()[0].strip()
    assert hint == f"capctl --results {results} evaluate --run 1"  # the real run id, this command's --results
    ev = _run_hint(hint)
    assert ev.exit_code == 0 and "evaluation run 2:" in ev.output, ev.output


def test_a_controller_rollouts_hint_runs_as_printed(tmp_path):
    """``rollout --controller pd --profile smoke --results DIR`` prints ``next: capctl --results DIR imitate
    --exp 1 --profile smoke --rollout ID``; typed as printed, it trains (and evaluates) a learner."""
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(results), "rollout", "--exp", "1", "--controller", "pd",
                                 "--profile", "smoke"])
    assert r.exit_code == 0, r.output
    hint = _next(r.output)
    assert hint == f"capctl --results {results} imitate --exp 1 --profile smoke --rollout 1", hint
    im = _run_hint(hint)
    assert im.exit_code == 0 and "learner run 2 finished" in im.output and "evaluation run 3:" in im.output, im.output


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


def _typed(monkeypatch, cwd: Path, *args: str, **env: str):
    """The same in this process (quicker): ``capctl ARGS`` typed in ``cwd`` with only ``env`` of capctl's set."""
    monkeypatch.chdir(cwd)
    unset = {k: None for k in ("CAPCTL_RESULTS", "CAPCTL_DB", "CAPCTL_EXPERIMENTS")}
    return CliRunner(env={**unset, **env}).invoke(app, list(args))


def _tree(d: Path) -> set[Path]:
    return {p.relative_to(d) for p in d.rglob("*")}


def _says_where_it_looked(err: str, proj: Path) -> None:
    err = err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"no results database at {proj / 'results' / 'capctl.db'}" in err, err
    assert f"next to {proj / 'experiments.toml'}" in err and "--results DIR, --db URL or CAPCTL_DB" in err, err


def test_runs_from_elsewhere_creates_nothing_and_says_where_it_looked(tmp_path):
    """``cd elsewhere && capctl runs``, a process of its own: exit 2, one line, nothing created anywhere."""
    proj = _project(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    before = _tree(tmp_path)
    r = _capctl(elsewhere, "runs", CAPCTL_EXPERIMENTS=str(proj / "experiments.toml"))
    assert r.returncode == 2 and not r.stdout, r
    _says_where_it_looked(r.stderr, proj)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("cmd", [["runs", "show", "1"], ["report", "--baseline"], ["status"],
                                 ["plot", "trace", "--run", "1"], ["export", "--out", "bundle"]])
def test_a_read_only_command_creates_no_database_and_says_where_it_looked(tmp_path, monkeypatch, cmd):
    proj = _project(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    before = _tree(tmp_path)
    r = _typed(monkeypatch, elsewhere, *cmd, CAPCTL_EXPERIMENTS=str(proj / "experiments.toml"))
    assert r.exit_code == 2 and not r.stdout, r.output
    _says_where_it_looked(r.stderr, proj)
    assert _tree(tmp_path) == before  # nothing created, here or there


def test_every_command_uses_the_database_next_to_the_matrix_wherever_it_is_typed(tmp_path, monkeypatch):
    proj = _project(tmp_path)
    a, b = tmp_path / "a", proj / "sub"
    a.mkdir()
    b.mkdir()
    toml = {"CAPCTL_EXPERIMENTS": str(proj / "experiments.toml")}
    db = proj / "results" / "capctl.db"
    pd = ("evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot")
    first = _typed(monkeypatch, a, *pd, **toml)
    assert first.exit_code == 0, first.output
    assert db.exists() and not (a / "results").exists()
    assert [ln for ln in first.stderr.splitlines() if "results database" in ln] == [f"new results database: {db}"]
    # from another directory (the matrix found through CAPCTL_EXPERIMENTS) and from the project's own root
    # (found as ./experiments.toml), the same database, and no new one is announced
    for cwd, env, shown in ((b, toml, str(db)), (proj, {}, "sqlite:///results/capctl.db")):
        r = _typed(monkeypatch, cwd, "runs", **env)
        assert r.exit_code == 0 and shown in r.stdout and "eval pd" in r.stdout, r.output
    again = _typed(monkeypatch, b, *pd, "--force", **toml)
    assert again.exit_code == 0 and "evaluation run 2:" in again.stdout, again.output
    assert "new results database" not in again.stderr and not (b / "results").exists()
    # --results and CAPCTL_RESULTS still choose another directory (a new database, announced)
    other = tmp_path / "other"
    r = _typed(monkeypatch, a, "--results", str(other), *pd, **toml)
    assert r.exit_code == 0 and f"new results database: {other / 'capctl.db'}" in r.stderr, r.output
    r = _typed(monkeypatch, a, "runs", CAPCTL_RESULTS=str(other), **toml)
    assert r.exit_code == 0 and str(other / "capctl.db") in r.stdout, r.output


def test_from_the_repository_root_the_default_is_results_as_before(monkeypatch, tmp_path):
    from capctl.cli.app import results_dir, state

    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(state, "results", None)
    monkeypatch.setattr(state, "experiments", None)
    assert results_dir() == Path("results")
    monkeypatch.chdir(ROOT / "capctl")  # below the root: the root's results/, absolute
    assert results_dir() == ROOT / "results"
    monkeypatch.setattr(state, "experiments", tmp_path / "none.toml")  # no matrix to stand beside: ./results
    assert results_dir() == Path("results")


def test_an_errors_commands_carry_this_commands_results(tmp_path):
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(results), "imitate", "--exp", "3", "--profile", "smoke"])
    assert r.exit_code == 2, r.output
    assert f"`capctl --results {results} train expert --exp 3 --profile smoke`" in r.output, r.output
    assert f"`capctl --results {results} rollout --exp 3`" in r.output, r.output


# ------------------------------------------------------------------------------------ --tensorboard
def _scalars(d: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(d))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_mirrors_the_recorded_curves_of_an_expert_and_a_learner(tmp_path):
    """``--tensorboard DIR`` on train expert and imitate: one event directory per run (SB3's logger),
    holding every point of the run's curve as the database records it; a file as DIR: exit 2, nothing run."""
    import numpy as np

    from capctl.store import repo

    results, tb = tmp_path / "results", tmp_path / "tb"
    cli = lambda *a: CliRunner().invoke(app, ["--results", str(results), *a])
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--timesteps", "400", "--no-evaluate",
            "--tensorboard", str(tb))
    assert r.exit_code == 0, r.output
    assert f"watch them with: tensorboard --logdir {tb}" in r.output
    r = cli("rollout", "--exp", "1", "--controller", "pd", "--profile", "smoke")
    assert r.exit_code == 0, r.output
    r = cli("imitate", "--exp", "1", "--profile", "smoke", "--rollout", "2", "--no-evaluate", "--tensorboard", str(tb))
    assert r.exit_code == 0, r.output
    st = Store(f"sqlite:///{results / 'capctl.db'}", results)
    dirs = sorted(p.name for p in tb.iterdir())
    runs = {r.id: r for r in repo.list_runs(st)}
    assert dirs == [f"run1_{runs[1].name}", f"run3_{runs[3].name}"], dirs
    for rid in (1, 3):
        stored: dict[str, list[tuple[int, float]]] = {}
        for step, name, value in repo.metrics_of(st, rid):
            stored.setdefault(name, []).append((step, value))
        seen = _scalars(tb / f"run{rid}_{runs[rid].name}")
        assert stored and set(seen) == set(stored), (sorted(seen), sorted(stored))
        for name, points in stored.items():
            got = seen[name]
            assert [s for s, _ in got] == [s for s, _ in points], name
            np.testing.assert_allclose([v for _, v in got], [v for _, v in points], rtol=1e-6, err_msg=name)
    st.dispose()
    (tmp_path / "file").write_text("")
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--tensorboard", str(tmp_path / "file"))
    assert r.exit_code == 2 and "is a file, not a directory" in r.output and "Traceback" not in r.output
