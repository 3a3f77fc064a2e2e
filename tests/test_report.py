"""capctl report / capctl plot on one smoke database built through the CLI.

The database: a SAC expert of experiment 1 (smoke profile), its rollouts, a GAIL-SAC learner
(evaluated by ``imitate``), the expert's evaluation and PD evaluations of experiments 1 and 2.
Expected numbers are computed from ``eval_results`` with sqlite3 directly, not through capctl.
"""

from __future__ import annotations

import io
import json
import math
import re
import shutil
import sqlite3
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from capctl.cli import app

ROOT = Path(__file__).resolve().parents[1]
PAPER_T2 = {"learner": (13.7349, 0.9331, 116.3232, 1.1510), "expert": (10.6214, 0.9824, 110.3312, 0.8788)}
METRICS = ("RMS", "duty cycle", "max", "min")
COLUMNS = {"RMS": "rms_deg", "duty cycle": "duty_cycle", "max": "max_deg", "min": "min_deg"}


def _cli(results: Path, *args: str):
    return CliRunner().invoke(app, ["--results", str(results), *args])


def _ok(r):
    assert r.exit_code == 0, r.output
    return r


def _c(results: Path, cmd: str) -> str:
    """A suggested command as a report run with ``--results results`` prints it (the option carried)."""
    return cmd.replace("capctl ", f"capctl --results {results} ", 1)


def _db(results: Path) -> sqlite3.Connection:
    con = sqlite3.connect(results / "capctl.db")
    con.row_factory = sqlite3.Row
    return con


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("report") / "results"
    _ok(_cli(d, "train", "expert", "--exp", "1", "--profile", "smoke"))
    _ok(_cli(d, "rollout", "--exp", "1"))
    _ok(_cli(d, "imitate", "--exp", "1", "--profile", "smoke"))  # trains the GAIL-SAC learner and evaluates it
    con = _db(d)
    expert = con.execute("select id from runs where kind='expert'").fetchone()[0]
    con.close()
    _ok(_cli(d, "evaluate", "--run", str(expert), "--no-plot"))
    _ok(_cli(d, "evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot"))
    _ok(_cli(d, "evaluate", "--exp", "2", "--controller", "pd", "--profile", "smoke", "--no-plot"))
    return d


@pytest.fixture(scope="module")
def ids(results) -> dict[str, int]:
    con = _db(results)
    q = lambda sql: con.execute(sql).fetchone()[0]
    out = {"expert": q("select id from runs where kind='expert'"),
           "learner": q("select id from runs where kind='learner'")}
    out["expert_eval"] = q(f"select id from runs where kind='evaluation' and parent_run_id={out['expert']}")
    out["learner_eval"] = q(f"select id from runs where kind='evaluation' and parent_run_id={out['learner']}")
    out["pd1_eval"] = q("select r.id from runs r join experiments e on r.experiment_id=e.id "
                        "where r.kind='evaluation' and r.parent_run_id is null and e.key='1'")
    con.close()
    return out


def _expected(results: Path, eval_ids: list[int]) -> dict[str, float]:
    """The mean over seeds of each evaluation's mean over its initial states, straight from sqlite."""
    con = _db(results)
    per = [con.execute("select avg(rms_deg), avg(duty_cycle), avg(max_deg), avg(min_deg), count(*) "
                       "from eval_results where run_id=?", (i,)).fetchone() for i in eval_ids]
    con.close()
    assert all(p[4] == 6 for p in per)
    return {m: sum(p[k] for p in per) / len(per) for k, m in enumerate(METRICS)}


def _csv(r) -> pd.DataFrame:
    return pd.read_csv(io.StringIO(r.stdout), dtype={"exp": str, "runs": str, "evals": str})


# ------------------------------------------------------------------------------------ tables
def test_table2_csv_numbers_come_from_eval_results(results, ids):
    df = _csv(_ok(_cli(results, "report", "--table", "2", "--format", "csv")))
    assert list(df["row"]) == ["learner", "expert"] and list(df["exp"]) == ["1", "1"]
    assert list(df.columns[:6]) == ["exp", "row", *METRICS]
    for role in ("learner", "expert"):
        row = df[df["row"] == role].iloc[0]
        assert int(row["evals"]) == ids[f"{role}_eval"] and int(row["runs"]) == ids[role]
        assert row["n_seeds"] == 1 and row["T (s)"] == 20.0
        for m, v in _expected(results, [ids[f"{role}_eval"]]).items():
            assert row[m] == pytest.approx(v, rel=1e-12, abs=1e-12)


def test_table2_with_paper_values_and_differences(results):
    df = _csv(_ok(_cli(results, "report", "--table", "2", "--paper", "--format", "csv")))
    cols = list(df.columns)
    for m in METRICS:
        assert cols.index(f"{m} paper") == cols.index(m) + 1 and cols.index(f"{m} diff") == cols.index(m) + 2
    for role, published in PAPER_T2.items():
        row = df[df["row"] == role].iloc[0]
        for m, p in zip(METRICS, published):
            assert row[f"{m} paper"] == pytest.approx(p)
            assert row[f"{m} diff"] == pytest.approx(row[m] - p)
    md = _ok(_cli(results, "report", "--table", "2", "--paper", "--format", "markdown")).stdout
    assert "13.7349" in md and "0.9331" in md and "116.3232" in md and "1.1510" in md
    learner = next(line for line in md.splitlines() if line.startswith("| 1 | learner |"))
    cells = [c.strip() for c in learner.strip("|").split("|")]
    assert cells[3] == "13.7349" and cells[4] == f"{float(cells[2]) - 13.7349:+.4f}"
    rich = _ok(_cli(results, "report", "--table", "2", "--paper")).stdout
    assert "Table 2" in rich and "13.7349" in rich and "10.6214" in rich and "measured - paper" in rich


def test_every_format_parses(results):
    md = _ok(_cli(results, "report", "--table", "2", "--format", "markdown")).stdout.splitlines()
    header = next(i for i, line in enumerate(md) if line.startswith("| exp | row | RMS |"))
    assert re.fullmatch(r"\|( -{3}:? \|)+", md[header + 1])
    body = [line for line in md[header + 2:] if line.startswith("|")]
    assert len(body) == 2
    tex = _ok(_cli(results, "report", "--table", "2", "--format", "latex")).stdout
    assert tex.count(r"\begin{tabular}") == 1 and tex.count(r"\end{tabular}") == 1
    inner = tex.split(r"\begin{tabular}")[1].split(r"\end{tabular}")[0]
    rows = [line for line in inner.splitlines() if line.rstrip().endswith(r"\\")]
    assert len(rows) == 1 + 2  # header + learner + expert
    assert all(line.count("&") == rows[0].count("&") for line in rows)
    assert r"\caption{Table 2" in tex and "n\\_seeds" in tex
    out = results.parent / "t2.tex"
    r = _ok(_cli(results, "report", "--table", "2", "--format", "latex", "--out", str(out)))
    assert out.read_text() == tex and "wrote" in r.output
    t1 = _csv(_ok(_cli(results, "report", "--table", "1", "--format", "csv")))
    from capctl.config import load_matrix

    assert list(t1["exp"]) == [e.key for e in load_matrix(ROOT / "experiments.toml").experiments]
    assert "x_fail" in t1.set_index("exp").loc["2", "perturbations"]


def test_default_profile_is_the_newest_evaluations(results):
    r = _ok(_cli(results, "report", "--table", "2"))
    assert "profile smoke" in r.stdout and "newest finished evaluation" in r.stdout
    r = _cli(results, "report", "--table", "2", "--profile", "quick", "--missing")
    assert r.exit_code == 1  # nothing of the quick profile: no row, the missing list instead
    assert _c(results, "capctl train expert --exp 1 --profile quick") in r.stdout


def test_table3_names_the_missing_runs_and_commands(results):
    r = _cli(results, "report", "--table", "3", "--missing")
    assert r.exit_code == 1, r.output  # no row printed
    out = r.stdout
    assert _c(results, "capctl train expert --exp 8 --profile smoke") in out
    assert _c(results, "capctl rollout --exp 8") in out and _c(results, "capctl imitate --exp 8 --profile smoke") in out
    assert "experiment 8, expert" in out and "experiment 8, learner" in out
    from capctl.config import load_matrix
    from capctl.report import tables
    from capctl.store.db import Store

    df = tables.paper_table(Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results),
                            load_matrix(ROOT / "experiments.toml"), 3)
    assert df.empty and {(m.exp, m.row) for m in df.attrs["missing"]} == {("8", "learner"), ("8", "expert")}


def test_missing_evaluation_and_several_seeds(results, tmp_path, ids):
    """A second seed without an evaluation is named with its command; evaluated, it makes mean and std."""
    d = tmp_path / "results"
    shutil.copytree(results, d)
    _ok(_cli(d, "train", "expert", "--exp", "1", "--profile", "smoke", "--seed", "1", "--no-evaluate"))
    con = _db(d)
    seed1 = con.execute("select id from runs where kind='expert' and seed=1").fetchone()[0]
    con.close()
    r = _ok(_cli(d, "report", "--table", "2"))
    assert "1 run missing" in r.stdout and "capctl evaluate" not in r.stdout  # the rows and one line
    r = _ok(_cli(d, "report", "--table", "2", "--missing"))
    assert _c(d, f"capctl evaluate --run {seed1} --profile smoke") in r.stdout and f"run {seed1} (seed 1)" in r.stdout
    _ok(_cli(d, "evaluate", "--run", str(seed1), "--no-plot"))
    df = _csv(_ok(_cli(d, "report", "--table", "2", "--format", "csv")))
    row = df[df["row"] == "expert"].iloc[0]
    con = _db(d)
    ev1 = con.execute("select id from runs where kind='evaluation' and parent_run_id=?", (seed1,)).fetchone()[0]
    per = [[con.execute(f"select avg({COLUMNS[m]}) from eval_results where run_id=?", (e,)).fetchone()[0]
            for m in METRICS] for e in (ids["expert_eval"], ev1)]
    con.close()
    assert row["n_seeds"] == 2 and row["runs"] == f"{ids['expert']} {seed1}"
    for k, m in enumerate(METRICS):
        a, b = per[0][k], per[1][k]
        assert row[m] == pytest.approx((a + b) / 2)
        assert row[f"{m} std"] == pytest.approx(abs(a - b) / math.sqrt(2))  # sample std of two values
    assert df[df["row"] == "learner"].iloc[0]["n_seeds"] == 1
    assert "±" in _ok(_cli(d, "report", "--table", "2", "--format", "markdown")).stdout


def test_baseline_and_ablations(results, ids):
    df = _csv(_ok(_cli(results, "report", "--baseline", "--format", "csv")))
    assert [tuple(x) for x in df[["exp", "row"]].values] == [("1", "PD"), ("1", "expert"), ("1", "learner"),
                                                             ("2", "PD")]
    pd1 = df[(df["exp"] == "1") & (df["row"] == "PD")].iloc[0]
    for m, v in _expected(results, [ids["pd1_eval"]]).items():
        assert pd1[m] == pytest.approx(v)
    r = _ok(_cli(results, "report", "--baseline", "--exp", "2", "--missing"))
    assert _c(results, "capctl train expert --exp 2 --profile smoke") in r.stdout

    r = _ok(_cli(results, "report", "--ablation", "learner", "--format", "markdown", "--missing"))
    assert "| 1 | GAIL-SAC |" in r.stdout
    assert _c(results, "capctl imitate --exp 1 --learner ppo --timesteps 2048 --profile smoke") in r.stdout
    r = _ok(_cli(results, "report", "--ablation", "expert-buffer", "--format", "markdown", "--missing"))
    assert "| 1 | all expert transitions |" in r.stdout and "--expert-buffer" in r.stdout
    r = _ok(_cli(results, "report", "--ablation", "reward", "--format", "markdown", "--missing"))
    assert "| 1 | refined reward |" in r.stdout
    assert _c(results, "capctl train expert --exp 1 --reward previous --profile smoke") in r.stdout
    r = _ok(_cli(results, "report", "--ablation", "reward", "--format", "markdown"))  # stdout: the document only
    assert "| 1 | refined reward |" in r.stdout and "capctl" not in r.stdout and "runs missing" in r.stderr
    r = _cli(results, "report", "--ablation", "algo", "--missing")
    assert r.exit_code == 1 and _c(results, "capctl train expert --exp 2 --algo ddpg --profile smoke") in r.stdout


def test_bad_input_is_one_line_and_exit_2(results):
    for args, needle in [(["report", "--table", "7"], "no table 7"),
                         (["report", "--ablation", "nope"], "unknown ablation"),
                         (["report"], "give one of"),
                         (["report", "--table", "2", "--baseline"], "give one of"),
                         (["report", "--table", "2", "--format", "html"], "unknown format"),
                         (["report", "--table", "2", "--profile", "nope"], "profile 'nope'"),
                         (["report", "--table", "1", "--paper"], "--paper"),
                         (["plot", "trace", "--run", "9999"], "run 9999 is not in"),
                         (["plot", "trace", "--exp-group", "nope"], "unknown experiment group"),
                         (["plot", "curves", "--exp", "99"], "experiment 99"),
                         (["plot", "curves", "--exp", "1", "--ablation", "reward"], "different reward")]:
        r = _cli(results, *args)
        assert r.exit_code == 2, (args, r.output)
        assert needle in r.output and "Traceback" not in r.output, (args, r.output)


# ------------------------------------------------------------------------------------ figures
def _png(path: Path) -> None:
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.with_suffix(".pdf").exists() and path.with_suffix(".pdf").stat().st_size > 1000


def _figure_path(output: str) -> Path:
    return Path(re.search(r"figure: (\S+\.png)", output.replace("\n", "")).group(1))


def test_trace_figures(results, ids, tmp_path):
    r = _ok(_cli(results, "plot", "trace", "--run", str(ids["learner_eval"]), "--out", str(tmp_path)))
    p = _figure_path(r.stdout)
    assert p.parent == tmp_path and p.name == f"exp01_run{ids['learner']}_trace.png"
    _png(p)
    r = _ok(_cli(results, "plot", "trace", "--run", str(ids["expert"])))  # an expert run: its evaluation
    p = _figure_path(r.stdout)
    assert p.parent == results / "figures"
    _png(p)
    r = _ok(_cli(results, "plot", "trace", "--exp-group", "single-failure", "--role", "pd", "--out", str(tmp_path)))
    _png(_figure_path(r.stdout))
    assert _c(results, "capctl evaluate --exp 3 --controller pd --profile smoke") in r.stdout
    r = _cli(results, "plot", "trace", "--exp-group", "two-failures")
    assert r.exit_code == 1 and _c(results, "capctl train expert --exp 12 --profile smoke") in r.stdout


def test_trace_with_a_changed_artifact_is_refused(results, ids, tmp_path):
    d = tmp_path / "results"
    shutil.copytree(results, d)
    con = _db(d)
    path = con.execute("select path from artifacts where run_id=? and kind='trace'", (ids["expert_eval"],)).fetchone()
    con.close()
    with open(d / path[0], "ab") as f:
        f.write(b"\0")
    r = _cli(d, "plot", "trace", "--run", str(ids["expert_eval"]))
    assert r.exit_code == 1 and "changed since it was recorded" in r.output


def test_curves(results, tmp_path, ids):
    r = _ok(_cli(results, "plot", "curves", "--exp", "1", "--out", str(tmp_path), "--window", "5"))
    _png(_figure_path(r.stdout))
    r = _ok(_cli(results, "plot", "curves", "--exp", "1", "--ablation", "algo", "--out", str(tmp_path)))
    _png(_figure_path(r.stdout))
    assert _c(results, "capctl train expert --exp 1 --algo ddpg --profile smoke") in r.stdout
    from capctl.config import load_matrix
    from capctl.report import plots
    from capctl.store.db import Store

    fig = plots.curves_figure(Store(f"sqlite:///{results / 'capctl.db'}", results_dir=results),
                              load_matrix(ROOT / "experiments.toml"), ["1"], out_dir=tmp_path)
    assert fig.missing == [] and all(p.exists() for p in fig.paths)
    r = _cli(results, "plot", "curves", "--exp", "8")
    assert r.exit_code == 1 and _c(results, "capctl train expert --exp 8 --profile smoke") in r.stdout


def test_report_all_writes_an_index_of_existing_files(results, tmp_path):
    out = tmp_path / "report"
    _ok(_cli(results, "report", "--all", "--out", str(out)))
    index = (out / "index.md").read_text()
    links = [x.split("#")[0] for x in re.findall(r"\]\(([^)]+)\)", index)]
    assert links and all((out / link).is_file() for link in links), [x for x in links if not (out / x).is_file()]
    images = re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", index)
    assert len(images) >= 4  # expert, learner and PD traces, the learning curves, ...
    for img in images:
        _png(out / img)
    for name in ["table1", "table2", "table3", "table4", "table5", "table6", "baseline", "ablation-algo",
                 "ablation-reward", "ablation-learner", "ablation-expert-buffer"]:
        assert (out / "tables" / f"{name}.md").is_file() and (out / "tables" / f"{name}.csv").is_file()
        assert f"tables/{name}.csv" in index
    assert "| 1 | learner |" in index and "13.7349" in index  # Table 2 inline, with the paper's values
    # the rows first, then one line per table on what is missing; the list itself in missing.md
    assert "capctl train expert" not in index and "Missing runs" not in index
    assert re.search(r"_2 runs missing: `capctl --results \S+ report --table 3 --profile smoke --missing` lists them",
                     index)
    todo = (out / "missing.md").read_text()
    assert f"`{_c(results, 'capctl train expert --exp 8 --profile smoke')}`" in todo and '<a id="table3">' in todo
    assert "capctl evaluate --run ID" not in index + todo
    t2 = pd.read_csv(out / "tables" / "table2.csv")
    assert len(t2) == 2 and "RMS paper" in t2.columns
    assert len(pd.read_csv(out / "tables" / "table1.csv")) >= 14


def test_paper_toml_is_the_papers_tables():
    from capctl.report import tables

    raw = tomllib.loads((ROOT / "capctl" / "report" / "paper.toml").read_text())
    assert raw["source"]["title"] == "Imitation Learning for Satellite Attitude Control under Unknown Perturbations"
    assert raw["source"]["authors"] == ["Zhizhuo Zhang", "Hao Peng", "Xiaoli Bai"]
    assert {int(k): tuple(v["experiments"]) for k, v in raw["tables"].items()} == tables.PAPER_TABLES
    keys = {(r["table"], r["exp"], r["role"]) for r in raw["row"]}
    assert keys == {(n, e, role) for n, exps in tables.PAPER_TABLES.items() for e in exps
                    for role in ("learner", "expert")}
    vals = tables.paper_values()["rows"]
    assert vals[(2, "1", "learner")] == dict(zip(METRICS, PAPER_T2["learner"]))
    assert vals[(6, "11", "expert")] == {"RMS": 10.9631, "duty cycle": 0.9732, "max": 106.5313, "min": 0.6092}


def test_reports_import_neither_torch_nor_mujoco(results, ids, tmp_path):
    script = textwrap.dedent(f"""
        import json, sys
        from pathlib import Path
        from capctl.config import load_matrix
        from capctl.store.db import Store
        from capctl.report import plots, tables
        from capctl.report.site import write_all
        res = Path({str(results)!r})
        st = Store(f"sqlite:///{{res / 'capctl.db'}}", results_dir=res, create=False)
        m = load_matrix(Path({str(ROOT / 'experiments.toml')!r}))
        frames = [tables.paper_table(st, m, n, paper=True) for n in (2, 3, 4, 5, 6)]
        frames += [tables.table1(m), tables.baseline_table(st, m)]
        frames += [tables.ablation_table(st, m, k) for k in tables.ABLATIONS]
        texts = [tables.render(df, f) for df in frames for f in tables.FORMATS]
        out = Path({str(tmp_path)!r})
        plots.trace_figure(st, m, {ids['learner_eval']}, out)
        plots.curves_figure(st, m, ["1"], out_dir=out)
        plots.group_figure(st, m, "single-failure", "pd", out_dir=out)
        write_all(st, m, out / "all", None)
        bad = [k for k in ("torch", "mujoco", "stable_baselines3", "imitation", "capctl.pipeline", "typer",
                           "capctl.cli", "capctl.agents", "capctl.sim.env", "capctl.sim.task",
                           "capctl.evaluation.batch")
               if k in sys.modules]
        print(json.dumps({{"bad": bad, "n": len(texts)}}))
    """)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["bad"] == [] and got["n"] == 11 * 4


def test_missing_commands_follow_the_pipeline(tmp_path):
    """Synthetic rows (no training): what each kind of gap says to run."""
    from run_records import record

    from capctl.config import load_matrix
    from capctl.report import tables
    from capctl.store import repo
    from capctl.store.db import Store

    m = load_matrix(ROOT / "experiments.toml")
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)

    def run(kind, exp, status="finished", parent=None, seed=0, **cfg):
        e = m.experiment(exp)
        eid = repo.ensure_experiment(st, e.key, e.id, e.variant, e.description, e.perturbations)
        config = record(m, kind, exp, t=20.0, parent=parent, seed=seed, **cfg)  # as the pipeline records it
        rid = repo.create_run(st, name=f"{kind}{exp}", kind=kind, experiment_id=eid, config=config, versions={},
                              git_commit=None, seed=seed, algo="sac", reward="refined", profile="smoke",
                              parent_run_id=parent)
        repo.end_run(st, rid, status)
        return rid

    run("expert", "2", status="interrupted")
    unevaluated = run("expert", "3")
    with_rollout = run("expert", "4")
    ro = run("rollout", "4", parent=with_rollout)
    learner = run("learner", "4", parent=ro, method="gail", learner="sac", expert_buffer=None,
                  expert_run=with_rollout)
    df = tables.paper_table(st, m, 4, profile="smoke")
    assert df.empty
    got = {(x.exp, x.row): x.commands for x in df.attrs["missing"]}
    assert got[("2", "expert")] == ("capctl train expert --exp 2 --profile smoke --resume",)  # it evaluates
    assert got[("3", "expert")] == (f"capctl evaluate --run {unevaluated} --profile smoke",)
    assert got[("3", "learner")] == ("capctl rollout --exp 3", "capctl imitate --exp 3 --profile smoke")
    assert got[("4", "learner")] == (f"capctl evaluate --run {learner} --profile smoke",)
    assert got[("4", "expert")] == (f"capctl evaluate --run {with_rollout} --profile smoke",)
    assert all("ID" not in c for cmds in got.values() for c in cmds)  # a real run id, or no evaluate at all
    assert got[("2", "learner")][0] == "capctl train expert --exp 2 --profile smoke"
    # an evaluation at another T does not count (and says which T it has)
    ev = run("evaluation", "3", parent=unevaluated, horizon_s=2500.0)
    repo.add_eval_results(st, ev, [{"state_index": i, "initial_error_deg": 1.0, "rms_deg": 1.0, "duty_cycle": 1.0,
                                    "max_deg": 1.0, "min_deg": 1.0, "episode_return": 0.0} for i in range(6)])
    miss = next(x for x in tables.paper_table(st, m, 4, profile="smoke").attrs["missing"]
                if (x.exp, x.row) == ("3", "expert"))
    assert "at its T = 20 s" in miss.reason and "only at T = 2500 s" in miss.reason
    ev20 = run("evaluation", "3", parent=unevaluated, horizon_s=20.0)
    repo.add_eval_results(st, ev20, [{"state_index": i, "initial_error_deg": 1.0, "rms_deg": 2.0 + i,
                                      "duty_cycle": 0.5, "max_deg": 9.0, "min_deg": 0.5, "episode_return": 0.0}
                                     for i in range(6)])
    df = tables.paper_table(st, m, 4, profile="smoke", paper=True)
    row = df.iloc[0]
    assert (row["exp"], row["row"], row["RMS"], row["evals"]) == ("3", "expert", 4.5, str(ev20))
    assert row["RMS paper"] == 6.6081 and row["RMS diff"] == pytest.approx(4.5 - 6.6081)


# ------------------------------------------------------------------------------------ reading the output
def _wide_lines(text: str) -> list[str]:
    """Lines over 80 columns, less the soft-wrapped ones that carry a command or a config hash (one
    line to copy whole; a terminal wraps it)."""
    return [line for line in text.splitlines() if len(line) > 80 and "capctl " not in line
            and not re.search(r"\b[0-9a-f]{64}\b", line)]


def test_reports_lead_with_rows_and_one_summary_line(results, tmp_path, monkeypatch):
    """After the README's smoke run, report --baseline fits one screen: its rows, then one line on what
    is missing with the command that lists it and the one that queues it, both of which work."""
    monkeypatch.setenv("COLUMNS", "80")
    r = _ok(CliRunner().invoke(app, ["--results", str(results), "report", "--baseline"], terminal_width=80))
    lines = r.stdout.splitlines()
    assert len(lines) <= 40, r.stdout
    first_row = next(i for i, line in enumerate(lines) if line.strip().startswith("1    PD"))
    summary = [i for i, line in enumerate(lines) if "missing" in line]
    assert len(summary) == 1 and summary[0] > first_row, r.stdout
    line = lines[summary[0]]
    n = int(re.match(r"(\d+) runs missing: ", line).group(1))
    assert n > 10
    listing, queue = re.findall(r"`([^`]+)`", line)[:2]
    assert listing == _c(results, "capctl report --baseline --profile smoke --missing")
    assert "--profile smoke" in queue and queue.startswith(f"capctl --results {results} queue ")
    # the list behind the flag: every entry, each with its commands
    full = _ok(_cli(results, "report", "--baseline", "--profile", "smoke", "--missing")).stdout
    assert f"Missing runs ({n})" in full and full.count("  - experiment ") == n
    assert "ID" not in re.sub(r"[a-z]ID", "", full.split("Missing runs")[1])
    # the queue hint runs as printed (on a copy: it writes jobs)
    d = tmp_path / "results"
    shutil.copytree(results, d)
    args = queue.replace(f"--results {results}", f"--results {d}").split()[1:]
    q = CliRunner().invoke(app, args)
    assert q.exit_code == 0 and "queued" in q.output, q.output


def test_hints_carry_db_and_profile(results, tmp_path):
    """With --db (not --results), every suggested command names the same database and the profile."""
    url = f"sqlite:///{results / 'capctl.db'}"
    r = CliRunner().invoke(app, ["--db", url, "report", "--table", "3", "--missing"])
    assert r.exit_code == 1
    cmds = [line.strip() for line in r.stdout.splitlines() if line.strip().startswith("capctl")]
    assert cmds and all(c.startswith(f"capctl --db {url} ") for c in cmds), cmds
    assert all("--profile smoke" in c for c in cmds if " rollout " not in c), cmds
    r = CliRunner().invoke(app, ["--db", url, "report", "--table", "3"])
    assert f"`capctl --db {url} report --table 3 --profile smoke --missing`" in r.stdout
    # a password is never printed
    from capctl.cli import _common as rep

    monkey = rep.state.db
    try:
        rep.state.db = "postgresql://user:secret@host/db"
        assert rep.with_globals("capctl runs") == "capctl --db postgresql://user:***@host/db runs"
    finally:
        rep.state.db = monkey


def test_report_help_and_runs_show_say_the_profile(results, ids):
    r = _ok(CliRunner().invoke(app, ["report", "--help"], terminal_width=200))
    assert "newest finished" in r.output and "quick when it has none" in r.output
    r = _ok(_cli(results, "runs", "show", str(ids["expert"]), "--no-config"))
    assert re.search(r"^\s+profile\s+smoke$", r.stdout, re.M), r.stdout


def test_80_columns_no_cell_is_cut(results, ids, monkeypatch):
    """runs, evaluate and the reports at 80 columns, as a terminal and piped: no cell cut ("…"), every
    table line within 80 columns (a hint line is one soft-wrapped line), numbers whole."""
    from capctl.cli.app import console

    monkeypatch.setenv("COLUMNS", "80")
    runner = CliRunner()
    for terminal in (True, False):
        monkeypatch.setattr(console, "_force_terminal", terminal)
        for args in (["runs"], ["runs", "show", str(ids["expert_eval"]), "--no-config"],
                     ["evaluate", "--run", str(ids["expert"]), "--no-plot"],
                     ["report", "--table", "2", "--paper"], ["report", "--baseline"],
                     ["report", "--ablation", "expert-buffer"]):
            r = runner.invoke(app, ["--results", str(results), *args], terminal_width=80)
            assert r.exit_code == 0, (args, r.output)
            assert "…" not in r.output, (terminal, args, r.output)
            if args[-1] == "expert-buffer":  # text in brackets is the title's, not rich markup
                assert "[imitation]" in r.output, r.output
            if terminal or args[0] != "runs":
                assert not _wide_lines(r.output), (terminal, args, _wide_lines(r.output))
    # piped, the run list is one line per run (parseable with grep / awk), whatever its width
    monkeypatch.setattr(console, "_force_terminal", False)
    out = _ok(runner.invoke(app, ["--results", str(results), "runs"], terminal_width=80)).stdout
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    con = _db(results)
    n = con.execute("select count(*) from runs").fetchone()[0]
    con.close()
    assert len(rows) == n and all(row[-3] == "finished" or "finished" in row for row in rows)
    # the evaluation table keeps every number whole
    r = _ok(runner.invoke(app, ["--results", str(results), "evaluate", "--run", str(ids["expert"]), "--no-plot"],
                          terminal_width=80))
    con = _db(results)
    rms = [x[0] for x in con.execute("select rms_deg from eval_results where run_id=? order by state_index",
                                     (ids["expert_eval"],))]
    con.close()
    assert all(f"{v:.4f}" in r.stdout for v in rms)


# ------------------------------------------------------------------------------------ PD at any profile's T
def test_a_pd_evaluation_is_the_pd_row_of_every_profile_at_its_T(tmp_path):
    """A controller has no training budget: the PD evaluation made under ``smoke`` (T = 20 s) is the
    PD row of a profile with ten times the budget and other episodes at the same T, and of none at
    another T, whose report says where it counts."""
    proj = tmp_path / "proj"
    proj.mkdir()
    shutil.copytree(ROOT / "models", proj / "models")
    text = (ROOT / "experiments.toml").read_text()
    extra = textwrap.dedent("""\
        [profiles.bigger]
        description = "smoke's T, ten times its budget, longer training episodes"
        timesteps = 6000
        max_episode_steps = 400
        eval_horizon_s = 20.0

        [profiles.longer]
        description = "smoke with T = 30 s"
        timesteps = 600
        eval_horizon_s = 30.0

        """)
    (proj / "experiments.toml").write_text(text.replace("[profiles.smoke]\n", extra + "[profiles.smoke]\n", 1))
    res = tmp_path / "results"
    cli = lambda *a: CliRunner().invoke(app, ["--experiments", str(proj / "experiments.toml"), "--results", str(res),
                                              *a])
    ev = _ok(cli("evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot"))
    assert "PD row at T = 20 s in the reports of profiles bigger, smoke" in ev.stdout, ev.stdout
    for prof in ("smoke", "bigger"):
        df = pd.read_csv(io.StringIO(_ok(cli("report", "--baseline", "--exp", "1", "--profile", prof,
                                             "--format", "csv")).stdout), dtype={"exp": str, "evals": str})
        pd_row = df[df["row"] == "PD"]
        assert len(pd_row) == 1 and list(pd_row["evals"]) == ["1"], df.to_string()
        assert float(pd_row["T (s)"].iloc[0]) == 20.0
        listed = _ok(cli("report", "--baseline", "--exp", "1", "--profile", prof, "--missing")).stdout
        assert "PD evaluation" not in listed and "--controller pd" not in listed, listed
    r = cli("report", "--baseline", "--exp", "1", "--profile", "longer", "--missing")
    assert r.exit_code == 1 and "no row yet" in r.output, r.output  # nothing to print: exit 1, as before
    assert "no finished PD evaluation at T = 30 s (run 1 is at T = 20 s: in the reports of profiles bigger, smoke)" \
        in " ".join(r.output.split()), r.output


def test_a_learner_row_holds_learners_of_one_adam(tmp_path):
    """Learner seeds of SB3's per-tensor Adam and of the fused kernel are never averaged into one
    mean: the row takes the Adam of its newest finished learner (``lean`` and ``lockstep`` being one
    update, ``sb3`` and ``lean-sb3adam`` another) and names the runs it left out. Synthetic rows."""
    from run_records import record

    from capctl.config import load_matrix
    from capctl.pipeline.learners import LEARNER_TRAINERS
    from capctl.report import tables
    from capctl.runs import ADAM_OF_LEARNER_TRAINER
    from capctl.store import repo
    from capctl.store.db import Store

    assert {t for ts in LEARNER_TRAINERS.values() for t in ts} <= set(ADAM_OF_LEARNER_TRAINER)  # none unclassed
    m = load_matrix(ROOT / "experiments.toml")
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    e = m.experiment("1")
    eid = repo.ensure_experiment(st, e.key, e.id, e.variant, e.description, e.perturbations)

    def run(kind, parent=None, seed=0, duty=None, **cfg):
        config = record(m, kind, "1", t=20.0, parent=parent, seed=seed, **cfg)
        rid = repo.create_run(st, name=kind, kind=kind, experiment_id=eid, config=config, versions={},
                              git_commit=None, seed=seed, algo="sac", reward="refined", profile="smoke",
                              parent_run_id=parent)
        repo.end_run(st, rid, "finished")
        if duty is not None:
            ev = run("evaluation", parent=rid, horizon_s=20.0)
            repo.add_eval_results(st, ev, [{"state_index": i, "initial_error_deg": 1.0, "rms_deg": 5.0,
                                            "duty_cycle": duty, "max_deg": 9.0, "min_deg": 0.5,
                                            "episode_return": 0.0} for i in range(6)])
        return rid

    expert = run("expert", duty=0.9)
    ro = run("rollout", parent=expert)
    learner = dict(parent=ro, method="gail", learner="sac", expert_buffer=None, expert_run=expert)

    def row():
        df = tables.paper_table(st, m, 2, profile="smoke")
        got = df[df["row"] == "learner"].iloc[0]
        return got["runs"], got["duty cycle"], [n for n in df.attrs["notes"] if "left out" in n]

    fused0 = run("learner", seed=0, duty=0.2, trainer="lockstep", **learner)
    fused1 = run("learner", seed=1, duty=0.4, trainer="lean", **learner)
    assert row() == (f"{fused0} {fused1}", pytest.approx(0.3), [])  # lean and lockstep: one update
    sb3adam0 = run("learner", seed=0, duty=0.8, trainer="lean-sb3adam", **learner)
    runs, duty, notes = row()
    assert (runs, duty) == (str(sb3adam0), pytest.approx(0.8))  # not 0.8 and 0.4 averaged
    assert notes == [f"experiment 1, learner: left out run(s) {fused0} (trainer lockstep: fused Adam, not the "
                     "newest learner's per-tensor (a row holds one update))",
                     f"experiment 1, learner: left out run(s) {fused1} (trainer lean: fused Adam, not the newest "
                     "learner's per-tensor (a row holds one update))"], notes
    sb3_2 = run("learner", seed=2, duty=0.6, **learner)  # SB3's own learner: the same Adam as lean-sb3adam
    assert row()[:2] == (f"{sb3adam0} {sb3_2}", pytest.approx(0.7))
    # seed 0 trained again (another trainer of the same update, as session 24's re-trains): one run per
    # seed, the newest; the older one is named, never averaged in as another seed
    again0 = run("learner", seed=0, duty=0.5, trainer="lockstep-sb3adam", **learner)
    runs, duty, notes = row()
    assert (runs, duty) == (f"{again0} {sb3_2}", pytest.approx(0.55))
    assert (f"experiment 1, learner: left out run(s) {sb3adam0} (an older run of its seed (the newest run of each "
            "seed makes the row))") in notes, notes
    # the missing list and the CLI agree: nothing is missing, the note is printed
    out = CliRunner().invoke(app, ["--db", f"sqlite:///{tmp_path / 'capctl.db'}", "report", "--table", "2",
                                   "--profile", "smoke"])
    assert out.exit_code == 0, out.output
    assert f"left out run(s) {fused1} (trainer lean" in " ".join(out.output.split()), out.output


def test_an_expert_at_another_budget_is_a_measurement_beside_the_row(tmp_path):
    """An expert trained at another budget than the profile's for its experiment (``--timesteps``)
    does not replace the row's expert, however new; neither does a learner of it. The notes name
    both; with only such an expert, the missing list says why it does not count and what to run.
    Synthetic rows."""
    from run_records import record

    from capctl.config import load_matrix
    from capctl.report import tables
    from capctl.store import repo
    from capctl.store.db import Store

    m = load_matrix(ROOT / "experiments.toml")
    budget = m.budget("2", "smoke")
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)

    def run(kind, exp, parent=None, duty=None, **cfg):
        e = m.experiment(exp)
        eid = repo.ensure_experiment(st, e.key, e.id, e.variant, e.description, e.perturbations)
        config = record(m, kind, exp, t=20.0, parent=parent, **cfg)
        rid = repo.create_run(st, name=kind, kind=kind, experiment_id=eid, config=config, versions={},
                              git_commit=None, seed=0, algo="sac", reward="refined", profile="smoke",
                              parent_run_id=parent)
        repo.end_run(st, rid, "finished")
        if duty is not None:
            ev = run("evaluation", exp, parent=rid, horizon_s=20.0)
            repo.add_eval_results(st, ev, [{"state_index": i, "initial_error_deg": 1.0, "rms_deg": 5.0,
                                            "duty_cycle": duty, "max_deg": 9.0, "min_deg": 0.5,
                                            "episode_return": 0.0} for i in range(6)])
        return rid

    def learner_of(exp, expert, duty):
        ro = run("rollout", exp, parent=expert)
        return run("learner", exp, parent=ro, duty=duty, method="gail", learner="sac", expert_buffer=None,
                   expert_run=expert)

    row_expert = run("expert", "2", duty=0.5)
    row_learner = learner_of("2", row_expert, 0.4)
    longer = run("expert", "2", duty=0.9, total_timesteps=2 * budget)
    its_learner = learner_of("2", longer, 0.8)
    df = tables.paper_table(st, m, 4, profile="smoke")
    got = {r["row"]: (r["runs"], r["duty cycle"]) for _, r in df[df["exp"] == "2"].iterrows()}
    assert got == {"expert": (str(row_expert), pytest.approx(0.5)), "learner": (str(row_learner), pytest.approx(0.4))}
    notes = [n for n in df.attrs["notes"] if "left out" in n]
    assert notes == [f"experiment 2, learner: left out run(s) {its_learner} (imitates expert run {longer} of "
                     f"{2 * budget:,} steps, not profile smoke's {budget:,})",
                     f"experiment 2, expert: left out run(s) {longer} ({2 * budget:,} steps, not profile smoke's "
                     f"{budget:,} for this experiment)"], notes
    # only an expert of another budget: missing, with why, and the command that trains the row's
    only = run("expert", "3", duty=0.9, total_timesteps=2 * budget)
    learner_of("3", only, 0.8)
    miss = {x.row: x for x in tables.paper_table(st, m, 4, profile="smoke").attrs["missing"] if x.exp == "3"}
    assert f"left out: run {only} ({2 * budget:,} steps" in miss["expert"].reason, miss
    assert miss["expert"].commands == ("capctl train expert --exp 3 --profile smoke",)
    assert miss["learner"].commands == ("capctl train expert --exp 3 --profile smoke", "capctl rollout --exp 3",
                                        "capctl imitate --exp 3 --profile smoke"), miss["learner"]


def test_the_missing_learner_command_holds_one_gail_round_at_any_generator(tmp_path):
    """Under a profile whose budget is shorter than one GAIL round, the command a missing learner
    row suggests carries ``--timesteps`` of one round, for SAC's generator as for PPO's (imitate
    refuses a budget below a round)."""
    from capctl.config import load_matrix
    from capctl.report import tables
    from capctl.store.db import Store

    text = (ROOT / "experiments.toml").read_text()
    extra = '[profiles.tiny]\ndescription = "below one round"\ntimesteps = 100\ngen_train_timesteps = 200\n\n'
    (tmp_path / "experiments.toml").write_text(text.replace("[profiles.smoke]\n", extra + "[profiles.smoke]\n", 1))
    shutil.copytree(ROOT / "models", tmp_path / "models")
    m = load_matrix(tmp_path / "experiments.toml")
    st = Store(f"sqlite:///{tmp_path / 'capctl.db'}", results_dir=tmp_path)
    sac = next(x for x in tables.paper_table(st, m, 2, profile="tiny").attrs["missing"] if x.row == "learner")
    assert sac.commands[-1] == "capctl imitate --exp 1 --timesteps 200 --profile tiny", sac
    ppo = next(x for x in tables.ablation_table(st, m, "learner", profile="tiny").attrs["missing"]
               if x.row == "GAIL-PPO")
    assert "--learner ppo --timesteps 2048" in ppo.commands[-1], ppo
    smoke = next(x for x in tables.paper_table(st, m, 2, profile="smoke").attrs["missing"] if x.row == "learner")
    assert smoke.commands[-1] == "capctl imitate --exp 1 --profile smoke"  # a round fits: no --timesteps
