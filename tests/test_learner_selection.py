"""``learner_selection``: a GAIL learner that hands on the weights that score best from the
validation states, as the quick experts do; ``capctl runs select``, which makes that learner of the
checkpoints of one trained before its profile selected, without training it again."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capctl.cli import app

ROOT = Path(__file__).resolve().parents[1]
SELECTS = 'learner_selection = "best_validation"\nvalidation_horizon_s = 5.0\n'


def _matrices(where: Path) -> tuple[Path, Path]:
    """Two copies of the matrix beside one copy of its model: as it is, and with the smoke profile's
    learners selecting (the same env records, so one results directory holds the runs of both)."""
    text = (ROOT / "experiments.toml").read_text()
    assert "[profiles.smoke]\n" in text
    where.mkdir(parents=True, exist_ok=True)
    shutil.copytree(ROOT / "models", where / "models")
    plain, selects = where / "plain.toml", where / "selects.toml"
    plain.write_text(text)
    selects.write_text(text.replace("[profiles.smoke]\n", "[profiles.smoke]\n" + SELECTS, 1))
    return plain, selects


def _cli(toml: Path, results: Path, *args: str):
    return CliRunner().invoke(app, ["--experiments", str(toml), "--results", str(results), *args])


def _db(results: Path) -> sqlite3.Connection:
    con = sqlite3.connect(results / "capctl.db")
    con.row_factory = sqlite3.Row
    return con


def _learner(toml: Path, results: Path, seed: int = 0) -> None:
    for args in (("train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate"),
                 ("rollout", "--exp", "1", "--episodes", "2"),
                 ("imitate", "--exp", "1", "--profile", "smoke", "--seed", str(seed), "--no-evaluate")):
        r = _cli(toml, results, *args)
        assert r.exit_code == 0, r.output


def _val(con, run_id: int) -> dict[int, dict[str, float]]:
    out: dict[int, dict[str, float]] = {}
    for x in con.execute("select step, name, value from metrics where run_id=? and name like 'val_5s/%'", (run_id,)):
        out.setdefault(x["step"], {})[x["name"][len("val_5s/"):]] = x["value"]
    return out


def _arts(con, run_id: int) -> dict[str, list[sqlite3.Row]]:
    out: dict[str, list[sqlite3.Row]] = {}
    for a in con.execute("select * from artifacts where run_id=? order by step, id", (run_id,)):
        out.setdefault(a["kind"], []).append(a)
    return out


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Learner 3 trained under the plain matrix; then ``runs select 3`` under the selecting one; and,
    in a second results directory, the same learner trained under the selecting matrix."""
    where = tmp_path_factory.mktemp("selection")
    plain, selects = _matrices(where)
    a, b = where / "a", where / "b"
    _learner(plain, a)
    shutil.copytree(a, where / "before")  # learner 3 alone
    picked = _cli(selects, a, "runs", "select", "3", "--no-evaluate")
    _learner(selects, b)
    stacked = _cli(selects, b, "imitate", "--exp", "1", "--profile", "smoke", "--seed", "1", "--trainer",
                   "lockstep-sb3adam", "--no-evaluate")  # the campaign's learners: lockstep, one to a process
    assert stacked.exit_code == 0 and "Its model:" in stacked.output, stacked.output
    return plain, selects, a, b, picked


def test_runs_select_is_the_learner_its_training_with_the_selection_makes(made):
    plain, selects, a, b, picked = made
    assert picked.exit_code == 0, picked.output
    assert "run 4: run 3's training, its weights selected. Its model:" in picked.output
    con, conb = _db(a), _db(b)
    src, new = (con.execute("select * from runs where id=?", (i,)).fetchone() for i in (3, 4))
    cfg = json.loads(new["config"])
    assert cfg == {**json.loads(src["config"]), "selection": {"rule": "best_validation", "seed": 7000001,
                                                              "horizon_s": 5.0}}
    assert new["status"] == "finished" and new["timesteps_done"] == src["timesteps_done"] == 600
    assert (new["versions"], new["git_commit"]) == (src["versions"], src["git_commit"])  # its training's
    # the learner trained with the selection from the start: same config, scores and choice
    trained = conb.execute("select * from runs where kind='learner' and seed=0").fetchone()
    assert json.loads(trained["config"]) == cfg
    assert trained["config_hash"] == new["config_hash"]
    val = _val(con, 4)
    assert sorted(val) == [400, 600] and val == _val(conb, trained["id"])
    assert len({round(v["rms_deg"], 9) for v in val.values()}) == 2  # the rule was exercised, not a tie
    best = max(val, key=lambda k: (val[k]["duty_cycle"], -val[k]["rms_deg"], k))
    for c, rid in ((con, 4), (conb, trained["id"])):
        arts = _arts(c, rid)
        (model,), (final,) = arts["model"], arts["final_model"]
        assert model["step"] == best and final["step"] == 600
        meta = json.loads(model["meta"])
        assert meta["selected_step"] == best and meta["final_step"] == 600 and meta["validation"] == val[best]
        same = final if best == 600 else next(x for x in arts["checkpoint"] if x["step"] == best)
        assert model["sha256"] == same["sha256"]
    # a lockstep learner selects as a single one does
    (lk,) = conb.execute("select id from runs where kind='learner' and seed=1").fetchone()
    lval, larts = _val(conb, lk), _arts(conb, lk)
    lbest = max(lval, key=lambda k: (lval[k]["duty_cycle"], -lval[k]["rms_deg"], k))
    assert sorted(lval) == [400, 600] and larts["model"][0]["step"] == lbest and larts["final_model"][0]["step"] == 600
    meta = json.loads(_arts(con, 4)["model"][0]["meta"])
    assert meta["selected_from_run"] == 3 and "selected_with_commit" in meta
    # run 4's checkpoints and final weights are run 3's files; its curve is run 3's less the clock
    s3, s4 = _arts(con, 3), _arts(con, 4)
    assert [(x["path"], x["sha256"]) for x in s4["checkpoint"]] == [(x["path"], x["sha256"]) for x in s3["checkpoint"]]
    assert (s4["final_model"][0]["path"], s4["final_model"][0]["sha256"]) == (s3["model"][0]["path"],
                                                                              s3["model"][0]["sha256"])
    curve = "select step, name, value from metrics where run_id=? and name not like ? and name not like 'select/%'"
    m3 = con.execute(curve, (3, "clock/%")).fetchall()
    assert [tuple(x) for x in con.execute(curve, (4, "val_%")).fetchall()] == [tuple(x) for x in m3] and m3
    assert con.execute("select count(*) from metrics where run_id=4 and name like 'clock/%'").fetchone()[0] == 0
    assert con.execute("select count(*) from metrics where run_id=3 and name like 'clock/%'").fetchone()[0] > 0
    # the selecting matrix finds it: imitate and select again do nothing
    again = _cli(selects, a, "imitate", "--exp", "1", "--profile", "smoke", "--no-evaluate")
    assert again.exit_code == 0 and "learner run 4 already trained this exact config" in again.output, again.output
    again = _cli(selects, a, "runs", "select", "3", "--no-evaluate")
    assert again.exit_code == 0 and "run 4 is already run 3 with its profile's selection" in again.output


def test_the_report_takes_the_learner_of_its_profiles_selection(made):
    from capctl.config import load_matrix
    from capctl.queue.expand import queue_missing
    from capctl.report.bars import bar_data
    from capctl.report.tables import LEARNER, Catalog, paper_table
    from capctl.store import jobs as jobs_db
    from capctl.store.db import Store

    plain, selects, a, _, _ = made
    st = Store(f"sqlite:///{a / 'capctl.db'}", results_dir=a, create=False)
    try:
        for toml, row, out in ((plain, 3, 4), (selects, 4, 3)):
            cat = Catalog(st, load_matrix(toml))
            assert [r.id for r in cat.finished_per_seed(LEARNER, "1", "smoke")] == [row]
            (why,) = [why for r, why in cat.left_out(LEARNER, "1", "smoke") if r.id == out]
            assert "best_validation" in why if toml == plain else "hands on its final weights" in why
    finally:
        st.dispose()
    # under the selecting matrix, the database of the old learner alone asks for `runs select`
    before = a.parent / "before"
    st = Store(f"sqlite:///{before / 'capctl.db'}", results_dir=before, create=False)
    try:
        cat = Catalog(st, load_matrix(selects))
        assert cat.finished_per_seed(LEARNER, "1", "smoke") == []
        miss = cat.missing_run(LEARNER, "1", "smoke", cat.candidates(LEARNER, "1", "smoke"))
        assert miss.commands == ("capctl runs select 3",) and miss.run_id is None  # not "evaluate run 3"
        assert [r.id for r in cat.stand_ins(LEARNER, "1", "smoke")] == [3]
    finally:
        st.dispose()
    # evaluated, it stands in: the row shows it, marked, and stays missing
    shown = a.parent / "shown"
    shutil.copytree(before, shown)
    got = _cli(plain, shown, "evaluate", "--run", "3", "--profile", "smoke")
    assert got.exit_code == 0, got.output
    st = Store(f"sqlite:///{shown / 'capctl.db'}", results_dir=shown, create=False)
    try:
        cat = Catalog(st, load_matrix(selects))
        df = paper_table(cat, cat.matrix, 2, profile="smoke")
        assert df.loc[df["row"] == "learner", "runs"].tolist() == ["3*"]
        miss = [m for m in df.attrs["missing"] if m.row == "learner"]
        assert len(miss) == 1 and "standing in, marked *: run(s) 3" in miss[0].reason, df.attrs["missing"]
        assert any("3* stand in" in n for n in df.attrs["notes"]), df.attrs["notes"]
        bars = bar_data(cat, cat.matrix, "tables", profile="smoke").bars  # drawn hatched
        assert [k for k, b in bars.items() if b.stand_in] == [("1", "GAIL-SAC learner")], bars
    finally:
        st.dispose()
    # where its checkpoints are gone (a bundle ships none) the row asks for the learner again, and the
    # queue trains it: a learner job of the selecting config, not an evaluation of the old run
    bare = a.parent / "bare"
    shutil.copytree(before, bare)
    con = sqlite3.connect(bare / "capctl.db")
    con.execute("delete from artifacts where kind='checkpoint'")
    con.commit()
    con.close()
    st = Store(f"sqlite:///{bare / 'capctl.db'}", results_dir=bare, create=False)
    try:
        m = load_matrix(selects)
        cat = Catalog(st, m)
        miss = cat.missing_run(LEARNER, "1", "smoke", cat.candidates(LEARNER, "1", "smoke"))
        assert miss.commands == ("capctl imitate --exp 1 --profile smoke",), miss
        got = queue_missing(st, m, paper_table(cat, m, 2, profile="smoke").attrs["missing"], profile="smoke")
        jobs = [jobs_db.get_job(st, j) for j in got.jobs]
        assert [j.stage for j in jobs].count("imitate") == 1
        assert not [j for j in jobs if j.stage == "evaluate" and j.spec.get("run") == 3]
    finally:
        st.dispose()


def test_runs_select_reselects_a_selecting_learner_under_its_profiles_new_selection(made, tmp_path):
    """A learner that selected (run 4) is selected again, without training, once its profile's
    selection changes (three validation states, RMS first): a new run whose scores are made afresh
    under the new selection, never the source's six-state ones, from the source's checkpoints and its
    final weights (not its selected copy); its curve is the source's less its scores and choice."""
    from capctl.pipeline import ranked

    _, selects, a, _, _ = made
    shutil.copytree(a, tmp_path / "r")
    r = tmp_path / "r"
    changed = tmp_path / "changed.toml"
    more = 'validation_states = 3\nvalidation_rank = "rms_deg"\n'
    changed.write_text(selects.read_text().replace(SELECTS, SELECTS + more))
    shutil.copytree(ROOT / "models", tmp_path / "models")
    got = _cli(changed, r, "runs", "select", "4", "--no-evaluate")
    assert got.exit_code == 0 and "run 5: run 4's training, its weights selected." in got.output, got.output
    con = _db(r)
    src, new = (json.loads(con.execute("select config from runs where id=?", (i,)).fetchone()[0]) for i in (4, 5))
    assert new == {**src, "selection": {"rule": "best_validation", "seed": 7000001, "horizon_s": 5.0, "states": 3,
                                        "rank": "rms_deg"}}
    v4, v5 = _val(con, 4), _val(con, 5)
    assert sorted(v5) == sorted(v4) == [400, 600]
    assert all(v5[k]["rms_deg"] != pytest.approx(v4[k]["rms_deg"], rel=1e-6) for k in v5)  # three states, not six
    s4, s5 = _arts(con, 4), _arts(con, 5)
    assert [x["sha256"] for x in s5["checkpoint"]] == [x["sha256"] for x in s4["checkpoint"]]
    assert s5["final_model"][0]["sha256"] == s4["final_model"][0]["sha256"]  # the final weights, not 4's pick
    best = ranked(v5, "rms_deg")[0]
    assert s5["model"][0]["step"] == best
    assert con.execute("select count(*) from metrics where run_id=5 and name='select/selected_step'").fetchone()[0] == 1
    curve = ("select step, name, value from metrics where run_id=? and name not like 'val_%' "
             "and name not like 'select/%'")
    assert [tuple(x) for x in con.execute(curve, (5,))] == [tuple(x) for x in con.execute(curve, (4,))]
    again = _cli(changed, r, "runs", "select", "5", "--no-evaluate")
    assert again.exit_code == 2 and "selected its weights already, with its profile's selection" in again.output


def test_runs_select_refuses_what_it_cannot_select_writing_nothing(made, tmp_path):
    plain, selects, a, _, _ = made
    shutil.copytree(a, tmp_path / "r")
    r = tmp_path / "r"
    _cli(plain, r, "imitate", "--exp", "1", "--profile", "smoke", "--seed", "1", "--no-evaluate")
    con = _db(r)
    (seed1,) = con.execute("select id from runs where kind='learner' and seed=1").fetchone()
    (ck,) = con.execute("select path from artifacts where run_id=? and kind='checkpoint'", (seed1,)).fetchone()
    (r / ck).unlink()
    before = [tuple(x) for x in con.execute("select id, status, config_hash from runs")]
    for toml, run, msg in ((selects, "1", "is an expert run"), (selects, "4", "selected its weights already"),
                           (plain, "3", "learner_selection = \"final\""), (selects, str(seed1), "are not all here"),
                           (selects, "99", "run 99 is not in"), (selects, "x", "comma-separated integers")):
        got = _cli(toml, r, "runs", "select", run, "--no-evaluate")
        assert got.exit_code == 2 and msg in got.output and "Traceback" not in got.output, (run, got.output)
        assert "scoring" not in got.output  # refused before any work
    assert [tuple(x) for x in _db(r).execute("select id, status, config_hash from runs")] == before


def test_the_selection_study_rederives_a_learners_pick_at_its_horizon(made):
    """``studies/learner_selection.py`` scores a learner's checkpoints again: at the horizon the
    selecting learner was scored over (``--horizon 5``, the plain matrix's smoke profile having
    another), it finds the step and the validation duty that run 4 recorded from run 3's files."""
    import os
    import subprocess
    import sys

    plain, _, a, _, _ = made
    con = _db(a)
    val = _val(con, 4)
    (picked,) = con.execute("select step from artifacts where run_id=4 and kind='model'").fetchone()
    from capctl.config import load_matrix

    assert load_matrix(plain).profile("smoke").validation_horizon_s != 5.0  # so --horizon is what sets it
    study = [sys.executable, "studies/learner_selection.py", "--results", str(a), "--run", "3", "--profile", "smoke",
             "--horizon", "5"]
    env = {**os.environ, "CAPCTL_EXPERIMENTS": str(plain)}
    out = subprocess.run(study, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    (row,) = (x for x in out.stdout.splitlines() if x.startswith("| 3 |"))
    duty = f"{val[600]['duty_cycle']:.3f} / {val[picked]['duty_cycle']:.3f} ({picked:,})"
    assert row.startswith(f"| 3 | 1 | 2 | {duty} |"), row
