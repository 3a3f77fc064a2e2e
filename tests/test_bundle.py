"""Results bundles: capctl export / capctl import with real smoke-profile runs, real SQLite (and
PostgreSQL where a server can be started), through the CLI."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sqlite3
import threading
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capctl.cli import app
from capctl.store import bundle


def _cli(results: Path, *args: str):
    return CliRunner().invoke(app, ["--results", str(results), *args])


def _ok(r):
    assert r.exit_code == 0, r.output
    return r


def _db(d: Path) -> sqlite3.Connection:
    con = sqlite3.connect(d / "capctl.db")
    con.row_factory = sqlite3.Row
    return con


def _q(d: Path, sql: str, *args):
    con = _db(d)
    try:
        return [tuple(r) for r in con.execute(sql, args)]
    finally:
        con.close()


def _one_line_error(r, code: int = 2) -> str:
    assert r.exit_code == code, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error:"), r.output
    return lines[0]


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A results directory: a smoke SAC expert and its evaluation, its rollouts, a GAIL-SAC learner
    and its evaluation, the PD baseline's evaluation (and the checkpoints, replay buffers and
    discriminators that stay behind)."""
    d = tmp_path_factory.mktemp("bundle-source") / "results"
    _ok(_cli(d, "train", "expert", "--exp", "1", "--profile", "smoke"))
    expert = _q(d, "select id from runs where kind='expert'")[0][0]
    _ok(_cli(d, "evaluate", "--run", str(expert), "--no-plot"))
    _ok(_cli(d, "rollout", "--exp", "1"))
    _ok(_cli(d, "imitate", "--exp", "1", "--profile", "smoke"))  # trains the learner and evaluates it
    _ok(_cli(d, "evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot"))
    return d


@pytest.fixture(scope="module")
def ids(source) -> dict[str, int]:
    q = lambda sql: _q(source, sql)[0][0]  # noqa: E731
    return {"expert": q("select id from runs where kind='expert' and status='finished'"),
            "learner": q("select id from runs where kind='learner' and status='finished'")}


@pytest.fixture(scope="module")
def full(source, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bundle-full") / "bundle"
    r = _ok(_cli(source, "export", "--out", str(out), "--profile", "smoke"))
    assert "5 run(s) added" in r.output or "run(s) added" in r.output
    return out


def _identities(d: Path) -> set[tuple]:
    """Each run's identity with its references resolved to the referenced run's identity."""
    rows = {r[0]: r for r in _q(d, "select id, kind, seed, config from runs where status='finished'")}

    def ident(i):
        _, kind, seed, cfg = rows[i]
        cfg = json.loads(cfg)
        for k in bundle.REF_KEYS:
            if cfg.get(k) is not None:
                cfg[k] = ident(cfg[k])
        return (kind, seed, json.dumps(cfg, sort_keys=True))

    return {ident(i) for i in rows}


def _misnamed(d: Path) -> list[tuple]:
    """Evaluations and rollouts whose name gives another id than the run they were made from."""
    out = []
    for i, kind, name, cfg in _q(d, "select id, kind, name, config from runs where kind in ('evaluation', 'rollout')"):
        ref = json.loads(cfg).get("policy_run" if kind == "evaluation" else "expert_run")
        token = "__eval__run" if kind == "evaluation" else "__rollout__expert"
        if ref is not None and re.search(re.escape(token) + rf"{ref}(?!\d)", name) is None:
            out.append((i, name, ref))
    return out


# ------------------------------------------------------------------------------------ export
def test_bundle_ships_the_handed_on_weights_and_traces_only(source, full, ids):
    files = sorted(p.relative_to(full).as_posix() for p in full.rglob("*") if p.is_file())
    assert {f.split("/")[0] for f in files} == {".gitignore", "bundle.json", "capctl.db", "models", "traces"}
    assert all(p.stat().st_size < bundle.MAX_FILE_BYTES for p in full.rglob("*") if p.is_file())
    # every model and trace is named by its own sha256, and the database says so
    arts = _q(full, "select kind, path, sha256, size, meta from artifacts")
    assert sorted(k for k, *_ in arts) == ["model", "model", "trace", "trace", "trace"]
    for kind, path, sha, size, _meta in arts:
        assert path == f"{'models' if kind == 'model' else 'traces'}/{sha}{Path(path).suffix}"
        assert _sha(full / path) == sha and (full / path).stat().st_size == size
    assert len([f for f in files if f.startswith(("models/", "traces/"))]) == 5
    # the weights-only model: the actor's state dict, a tenth of the SB3 zip (no critics, no optimizers)
    for kind, path, _sha256, size, meta in arts:
        if kind == "model":
            meta = json.loads(meta)
            src = _q(source, "select path, size from artifacts where sha256=?", meta["source_sha256"])
            assert src and src[0][1] > 5 * size
            assert meta["format"] == "capctl-policy-v1"
            import torch

            payload = torch.load(full / path, weights_only=True)
            assert payload["state_dict"] and all(k.startswith("actor.") for k in payload["state_dict"])
    # rows: every finished run of the profile, with curves and per-state results
    kinds = _q(full, "select kind, count(*) from runs group by kind order by kind")
    assert kinds == [("evaluation", 3), ("expert", 1), ("learner", 1), ("rollout", 1)]
    assert _identities(full) == {i for i in _identities(source)}
    assert _q(full, "select count(*) from eval_results")[0][0] == 18
    for kind in ("expert", "learner"):
        n_src = _q(source, "select count(*) from metrics where run_id=?", ids[kind])[0][0]
        n_out = _q(full, "select count(*) from metrics m join runs r on m.run_id=r.id where r.kind=?", kind)[0][0]
        assert n_out == n_src > 0
    man = json.loads((full / "bundle.json").read_text())
    assert man["format"] == "capctl-bundle" and len(man["runs"]) == 6
    lo = {k for r in man["runs"] for k in r["left_out"]}
    assert {"checkpoint", "replay_buffer", "rollouts"} <= lo
    assert not (full / "capctl.db-wal").exists()


def test_the_bundle_carries_each_trainings_clock(source, full, ids):
    """What a training cost outlives its machine: the expert's and the learner's clock (the wall
    time at each checkpoint and at the end, and the seconds trained so far) are in the bundle,
    which has none of their checkpoints, and read back as the source's."""
    from capctl.store import queries
    from capctl.store.db import Store

    src, bun = Store(f"sqlite:///{source / 'capctl.db'}", source), Store(f"sqlite:///{full / 'capctl.db'}", full)
    try:
        for kind, rid in ids.items():
            ckpts = [st for (st,) in _q(source, "select step from artifacts where run_id=? and kind='checkpoint' "
                                                "order by step", rid)]
            total = _q(source, "select total_timesteps from runs where id=?", rid)[0][0]
            clock = queries.run_clock(src, rid)
            assert ckpts and [st for st, _ in clock] == sorted(set(ckpts) | {total}), (kind, ckpts, clock)
            times = [t for _, t in clock]
            assert times == sorted(times), clock
            secs = queries.metric_series(src, rid, queries.CLOCK_TRAIN)[1]
            assert len(secs) == len(clock) and all(b > a > 0 for a, b in zip(secs, secs[1:])), secs
            # the clocks agree (to the microseconds between reading the wall clock and the monotonic one)
            assert secs[-1] - secs[0] == pytest.approx(times[-1] - times[0], abs=0.01), (secs, times)
            [(bid,)] = _q(full, "select id from runs where kind=?", kind)  # one of each (the ids differ)
            assert not _q(full, "select id from artifacts where run_id=? and kind='checkpoint'", bid)
            assert queries.run_clock(bun, bid) == clock
            assert queries.train_seconds(bun, bid) == secs[-1]
    finally:
        src.dispose()
        bun.dispose()


def test_report_reads_a_bundle_in_place_without_changing_it(full):
    before = _sha(full / "capctl.db")
    r = _ok(_cli(full, "report", "--table", "2", "--paper", "--profile", "smoke"))
    assert "expert" in r.output and "learner" in r.output
    _ok(_cli(full, "report", "--baseline", "--exp", "1", "--profile", "smoke"))
    assert _sha(full / "capctl.db") == before
    # nothing else, but SQLite's transient files while this process holds the database (git ignores them)
    ignored = (full / ".gitignore").read_text().split()
    assert {p.name for p in full.iterdir()} - set(ignored) == {".gitignore", "bundle.json", "capctl.db", "models",
                                                               "traces"}


# ------------------------------------------------------------------------------------ import
def test_import_then_reevaluation_recomputes_the_stored_metrics(full, tmp_path):
    dest = tmp_path / "scratch"
    r = _ok(_cli(dest, "import", str(full)))
    assert "6 run(s) added" in r.output
    assert _identities(dest) == _identities(full)
    # the imported files are the bundle's, and verify
    for path, sha in _q(dest, "select path, sha256 from artifacts"):
        assert _sha(dest / path) == sha
    # configs point at this database's ids
    learner = _q(dest, "select id, config from runs where kind='learner'")[0]
    cfg = json.loads(learner[1])
    assert _q(dest, "select kind from runs where id=?", cfg["expert_run"]) == [("expert",)]
    assert _q(dest, "select kind from runs where id=?", cfg["rollout_run"]) == [("rollout",)]
    for kind in ("expert", "learner"):
        rid = _q(dest, "select id from runs where kind=?", kind)[0][0]
        stored = _q(dest, "select r.id from runs r where r.kind='evaluation' and r.parent_run_id=?", rid)
        assert len(stored) == 1
        # without --force: the imported evaluation is the stored one (same identity here)
        r = _ok(_cli(dest, "evaluate", "--run", str(rid), "--no-plot"))
        assert f"stored evaluation run {stored[0][0]}" in r.output
        r = _ok(_cli(dest, "evaluate", "--run", str(rid), "--force", "--no-plot"))
        assert f"stored evaluation run {stored[0][0]} of the same config" in r.output
        assert "(reproduced exactly)" in r.output
        evs = [i for (i,) in _q(dest, "select id from runs where kind='evaluation' and parent_run_id=? "
                                      "order by id", rid)]
        assert len(evs) == 2
        cols = "state_index, initial_error_deg, rms_deg, duty_cycle, max_deg, min_deg, episode_return"
        old, new = (_q(dest, f"select {cols} from eval_results where run_id=? order by state_index", e)
                    for e in evs)
        assert len(new) == 6 and new == old  # recomputed from the shipped weights, bit for bit


def test_imported_rollouts_are_remade_into_their_own_run_for_a_learner(full, source, tmp_path):
    """A bundle ships no trajectories: a learner of imported rollouts remakes them into that run
    (checked against its recorded statistics), and `capctl rollout` does the same, not a second run."""
    dest = tmp_path / "learn"
    _ok(_cli(dest, "import", str(full)))
    (ro,) = [i for (i,) in _q(dest, "select id from runs where kind='rollout'")]
    assert _q(dest, "select count(*) from artifacts where run_id=? and kind='rollouts'", ro) == [(0,)]
    r = _ok(_cli(dest, "imitate", "--exp", "1", "--profile", "smoke", "--seed", "1", "--no-evaluate"))
    assert _q(dest, "select id from runs where kind='rollout'") == [(ro,)]
    (path, sha), = _q(dest, "select path, sha256 from artifacts where run_id=? and kind='rollouts'", ro)
    assert (dest / path).exists()
    # the very trajectories the source made (deterministic rollouts of the shipped weights)
    assert _q(source, "select sha256 from artifacts where kind='rollouts'") == [(sha,)]
    (cfg,), = _q(dest, "select config from runs where kind='learner' and seed=1")
    assert json.loads(cfg)["rollout_run"] == ro
    r = _ok(_cli(dest, "rollout", "--exp", "1"))
    assert f"stored rollout run {ro}" in r.output

    # remade means that differ (another CPU's last digits, through the reward's "worse" term) are
    # kept with a warning; a different count of transitions is refused, and nothing is added
    for name, refused in (("rollout/mean_return", False), ("rollout/transitions", True)):
        other = tmp_path / name.replace("/", "-")
        _ok(_cli(other, "import", str(full)))
        con = _db(other)
        with con:
            con.execute("update metrics set value = value + 1 where name=?", (name,))
        con.close()
        r = _cli(other, "rollout", "--exp", "1")
        short = name.removeprefix("rollout/")
        if refused:
            assert r.exit_code == 1 and "are not the ones it recorded: transitions" in r.output, r.output
            assert _q(other, "select count(*) from artifacts where kind='rollouts'") == [(0,)]
        else:
            assert r.exit_code == 0 and f"differ from what it recorded beyond 1e-06: {short}" in r.output, r.output
            (meta,), = _q(other, "select meta from artifacts where kind='rollouts'")
            assert json.loads(meta)["differs_from_recorded"] == [short]
        assert _q(other, "select count(*) from runs where kind='rollout'") == [(1,)]


def test_a_remake_under_way_is_waited_for_and_used_not_repeated(full, tmp_path, matrix):
    """Two learners of one imported rollout run may start at once (two queue workers): the second
    waits for the first one's remake and uses its trajectories (before: both wrote the same files
    and recorded two artifacts, and the one reading them could die of SIGBUS)."""
    from filelock import FileLock

    from capctl.pipeline import rollouts
    from capctl.pipeline.runs import run_dir
    from capctl.runs import RolloutSpec
    from capctl.store import repo
    from capctl.store.db import Store

    dest = tmp_path / "race"
    _ok(_cli(dest, "import", str(full)))
    (ro_id,) = [i for (i,) in _q(dest, "select id from runs where kind='rollout'")]
    stores = [Store(f"sqlite:///{dest / 'capctl.db'}", results_dir=dest) for _ in range(2)]
    try:
        ro = repo.get_run(stores[0], ro_id)
        path = run_dir(stores[0], ro_id, f"{matrix.experiment('1').label}-rollout") / "trajectories"
        got: list = []
        second = threading.Thread(target=lambda: got.append(rollouts.restore_rollout_files(stores[1], matrix, ro)))
        with FileLock(path.with_name("trajectories.lock")):  # the first learner, remaking
            second.start()
            second.join(timeout=3.0)
            assert second.is_alive()  # waiting, having written nothing
            assert _q(dest, "select count(*) from artifacts where kind='rollouts'") == [(0,)]
            assert not path.exists()
            first = rollouts._remake_rollout(stores[0], matrix, ro, RolloutSpec.from_record(ro.config), path)
        second.join(timeout=60)
        assert not second.is_alive() and got == [first]
        assert _q(dest, "select count(*) from artifacts where kind='rollouts'") == [(1,)]
        assert sorted(p.name for p in path.parent.iterdir()) == ["trajectories", "trajectories.lock"]
    finally:
        for s in stores:
            s.dispose()


def test_an_export_that_adds_nothing_changes_no_byte(source, tmp_path):
    """Exporting again before a new run finished leaves the bundle as it was (git sees no change)."""
    out = tmp_path / "again"
    _ok(_cli(source, "export", "--out", str(out), "--profile", "smoke"))
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    r = _ok(_cli(source, "export", "--out", str(out), "--profile", "smoke"))
    assert "0 run(s) added" in r.output, r.output
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_import_twice_adds_nothing(full, tmp_path):
    dest = tmp_path / "twice"
    _ok(_cli(dest, "import", str(full)))
    counts = [_q(dest, f"select count(*) from {t}")[0][0] for t in ("runs", "metrics", "eval_results", "artifacts")]
    r = _ok(_cli(dest, "import", str(full)))
    assert "0 run(s) added" in r.output and "6 already there" in r.output and "0 file(s) copied" in r.output
    assert [_q(dest, f"select count(*) from {t}")[0][0] for t in ("runs", "metrics", "eval_results",
                                                                   "artifacts")] == counts
    # a bundle imported into itself is a no-op too
    r = _ok(_cli(full, "import", str(full)))
    assert "0 run(s) added" in r.output


def test_queuing_an_imported_bundles_pipeline_leaves_no_work(full, tmp_path):
    """On a new machine the campaign imports its bundle and queues its commands again: every run the
    bundle holds (expert, its rollouts, its learner, their evaluations, PD's) is a job added as done,
    rollouts and learners included, so ``capctl status`` counts only the work left (before, the
    rollout and learner jobs were queued, and a worker found their runs one by one)."""
    dest = tmp_path / "machine2"
    _ok(_cli(dest, "import", str(full)))
    r = _ok(_cli(dest, "queue", "--exp", "1", "--profile", "smoke"))
    n = _q(dest, "select count(*) from jobs")[0][0]
    assert f"{n} new job(s) queued ({n} of them done: their runs are stored), 0 already there" in r.output, r.output
    status = dict((stage, st) for stage, st in _q(dest, "select stage, status from jobs"))
    assert set(status) == {"expert", "rollout", "imitate", "evaluate"}
    assert _q(dest, "select stage, label from jobs where status != 'done'") == []
    runs = {k: n for k, n in _q(dest, "select kind, count(*) from runs group by kind")}
    made = {k: n for k, n in _q(dest, "select r.kind, count(*) from jobs j join runs r on r.id = j.run_id "
                                       "group by r.kind")}
    assert made == runs, (made, runs)  # each job's run is the bundle's own: nothing new to make
    r = _ok(_cli(dest, "queue", "--exp", "1", "--profile", "smoke"))
    assert "0 new job(s) queued" in r.output, r.output


def test_queuing_again_after_an_import_marks_the_queued_jobs_of_its_runs_done(full, tmp_path):
    """The other order: the pipeline queued first, the bundle imported after. Queuing it again marks
    each queued job whose run the bundle holds done with that run (its rollouts and learner too, as
    each one's expert job becomes done within the same expansion), so that ``capctl status`` counts
    only the work left; before, they stayed queued until a worker claimed and found each one."""
    dest = tmp_path / "machine2"
    r = _ok(_cli(dest, "queue", "--exp", "1", "--profile", "smoke"))
    n = _q(dest, "select count(*) from jobs")[0][0]
    assert _q(dest, "select count(*) from jobs where status = 'done'") == [(0,)], r.output
    _ok(_cli(dest, "import", str(full)))
    r = _ok(_cli(dest, "queue", "--exp", "1", "--profile", "smoke"))
    assert f"0 new job(s) queued, {n} already there ({n} of them queued, now done: their runs were stored since)" \
        in r.output, r.output
    assert _q(dest, "select stage, label from jobs where status != 'done'") == []
    runs = {k: c for k, c in _q(dest, "select kind, count(*) from runs group by kind")}
    made = {k: c for k, c in _q(dest, "select r.kind, count(*) from jobs j join runs r on r.id = j.run_id "
                                       "group by r.kind")}
    assert made == runs, (made, runs)  # each job's run is the bundle's own
    r = _ok(_cli(dest, "queue", "--exp", "1", "--profile", "smoke"))
    assert "now done" not in r.output and "0 new job(s) queued" in r.output, r.output


def _files(d: Path) -> dict[str, str]:
    """Every file of a directory and its sha256, less SQLite's -wal and -shm beside a database that is
    open (a reader's, in this process; the bundle's .gitignore leaves them out)."""
    return {str(f.relative_to(d)): _sha(f) for f in sorted(d.rglob("*"))
            if f.is_file() and not f.name.endswith(("-wal", "-shm"))}


def test_a_bundle_refuses_the_commands_that_write_runs_and_nothing_is_written(full, source, tmp_path):
    """A results bundle is read in place and grows only through ``capctl export`` (its models written
    once, no checkpoints or replay buffers, its bundle.json in step with its database): a command
    that would write runs or jobs into it is refused in one line that says how (a working database
    that imports it, then an export), exit 2, before anything is written. Before session 26,
    ``capctl --results results/quick train expert ...`` trained into the shipped bundle, checkpoints
    and replay buffers included, as the report's missing.md suggested."""
    before = _files(full)
    other = tmp_path / "other"
    _ok(_cli(source, "export", "--out", str(other), "--run", "1"))
    for args in (("train", "expert", "--exp", "1", "--profile", "smoke"),
                 ("evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--horizon", "1"),
                 ("rollout", "--exp", "1"), ("imitate", "--exp", "1", "--profile", "smoke"),
                 ("queue", "--exp", "1", "--profile", "smoke"), ("run", "--workers", "1"), ("runs", "resume", "1")):
        line = _one_line_error(_cli(full, *args))
        assert f"{full} is a results bundle" in line and "nothing was written" in line, (args, line)
        assert f"`capctl --results WORKDIR import {full}`" in line and f"export --out {full} --run ID" in line, line
    line = _one_line_error(_cli(full, "import", str(other)))  # a bundle into another: by export, which keeps
    assert f"`capctl --results {other} export --out {full}`" in line, line  # the bundle.json in step
    assert _files(full) == before
    # the reading commands read it as they did
    _ok(_cli(full, "report", "--table", "2"))
    _ok(_cli(full, "runs"))
    assert _files(full) == before


def test_a_bundles_report_sends_the_runs_it_lacks_to_the_working_database(full, tmp_path):
    """The runs a bundle's report lacks are made in the working database: missing.md's commands that
    write carry no ``--results`` of the bundle (they would be refused), its reading ones keep it, and
    a line under its title says how the runs reach the bundle (import it first, export after)."""
    out = tmp_path / "report"
    r = _ok(_cli(full, "report", "--all", "--out", str(out)))
    md = (out / "missing.md").read_text(encoding="utf-8")
    assert f"{full} is a results bundle: the commands that make runs write to the working database" in md, md
    assert f"`capctl import {full}`" in md and f"`capctl export --out {full} --queued`" in md, md
    cmds = re.findall(r"`(capctl [^`]*)`", md)
    making = [c for c in cmds if c.split()[1] in ("train", "imitate", "rollout", "evaluate", "queue", "run")]
    assert making and all("--results" not in c for c in making), making
    r = _cli(full, "report", "--ablation", "algo")  # no row yet in this bundle: exit 1, with what is missing
    assert r.exit_code == 1, r.output
    out = " ".join(r.output.split())
    assert f"`capctl --results {full} report --ablation algo" in out and "`capctl queue --missing" in out, out


def test_overlapping_bundles_merge(source, full, ids, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _ok(_cli(source, "export", "--out", str(a), "--run", str(ids["expert"])))  # the expert and its evaluation
    _ok(_cli(source, "export", "--out", str(b), "--run", str(ids["learner"])))  # the learner, its rollouts, expert
    assert _q(a, "select kind from runs order by id") == [("expert",), ("evaluation",)]
    assert sorted(_q(b, "select kind from runs")) == [("evaluation",), ("expert",), ("learner",), ("rollout",)]
    # b's ids are not the source's (its learner is run 3 there, 4 here): a name gives the id the run it
    # was made from has where the name is read, never another run's (before session 17 it kept the source's)
    assert _q(b, "select id from runs where kind='learner'") != [(ids["learner"],)]
    assert _misnamed(source) == [] and _misnamed(a) == [] and _misnamed(b) == []
    dest = tmp_path / "merged"
    _ok(_cli(dest, "import", str(a)))
    r = _ok(_cli(dest, "import", str(b)))
    assert "3 run(s) added" in r.output and "1 already there" in r.output  # the expert is b's and a's
    assert _q(dest, "select count(*) from runs where kind='expert'") == [(1,)]
    r = _ok(_cli(dest, "import", str(full)))
    assert "1 run(s) added (1 evaluation)" in r.output  # only the PD evaluation was new
    assert _identities(dest) == _identities(full) and _misnamed(dest) == []
    # exporting into a bundle extends it; a model file is written once and never rewritten
    model = next((a / "models").iterdir())
    stat = model.stat()
    r = _ok(_cli(source, "export", "--out", str(a), "--run", str(ids["learner"])))
    assert "3 run(s) added" in r.output and "1 already there" in r.output
    assert model.stat().st_mtime_ns == stat.st_mtime_ns and model.stat().st_ino == stat.st_ino
    assert _identities(a) == _identities(b) | _identities(a)
    man = json.loads((a / "bundle.json").read_text())
    assert [x["id"] for x in man["runs"]] == [1, 2, 3, 4, 5, 6][:len(man["runs"])] and len(man["runs"]) == 5


def test_a_changed_file_is_refused_and_nothing_written(full, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(full, bad)
    model = next((bad / "models").iterdir())
    model.write_bytes(model.read_bytes() + b"\0")
    dest = tmp_path / "dest"
    line = _one_line_error(_cli(dest, "import", str(bad)))
    assert "changed since it was exported" in line and "nothing imported" in line
    assert not (dest / "capctl.db").exists() or _q(dest, "select count(*) from runs") == [(0,)]
    assert not (dest / "models").exists() and not (dest / "traces").exists()


@pytest.mark.parametrize("what", ["per-state results", "model"])
def test_a_conflicting_run_is_refused_and_nothing_written(full, tmp_path, what):
    dest = tmp_path / "dest"
    _ok(_cli(dest, "import", str(full)))
    counts = [_q(dest, f"select count(*) from {t}")[0][0] for t in ("runs", "metrics", "eval_results", "artifacts")]
    files = sorted(p.name for p in dest.rglob("*") if p.is_file())
    other = tmp_path / "other"
    shutil.copytree(full, other)
    con = sqlite3.connect(other / "capctl.db")
    if what == "per-state results":  # the same evaluation with another duty cycle
        ev = con.execute("select id from runs where kind='evaluation' and parent_run_id is null").fetchone()[0]
        con.execute("update eval_results set duty_cycle = duty_cycle + 0.01 where run_id=? and state_index=2", (ev,))
        con.execute("update runs set versions = json_set(versions, '$.cpu', 'Other CPU, x86_64, avx2') where id=?",
                    (ev,))
    else:  # the same expert config with other weights
        row = con.execute("select a.id, a.meta from artifacts a join runs r on a.run_id=r.id "
                          "where r.kind='expert'").fetchone()
        meta = json.loads(row[1])
        meta["source_sha256"] = "0" * 64
        con.execute("update artifacts set meta=? where id=?", (json.dumps(meta), row[0]))
    # plus a new run, which must not be written either
    con.execute("insert into runs (name, kind, experiment_id, status, timesteps_done, config, config_hash, versions, "
                "started_at) select name || '-x', kind, experiment_id, status, 0, ?, ?, versions, started_at "
                "from runs where kind='expert'", (json.dumps({"x": 1}), _hash({"x": 1})))
    con.commit()
    con.close()
    line = _one_line_error(_cli(dest, "import", str(other)))
    assert "conflicts with run" in line and f"different {what}" in line and "nothing imported" in line
    if what == "per-state results":  # and where each was made, when the CPUs differ
        from capctl.provenance import cpu

        assert "made on Other CPU, x86_64, avx2, run" in line and f" on {cpu()} (docs/bundles.md" in line
    assert [_q(dest, f"select count(*) from {t}")[0][0] for t in ("runs", "metrics", "eval_results",
                                                                   "artifacts")] == counts
    assert sorted(p.name for p in dest.rglob("*") if p.is_file()) == files


def _hash(cfg: dict) -> str:
    from capctl.store.repo import config_hash

    return config_hash(cfg)


def test_export_queued_takes_the_queues_runs_not_those_trained_beside_them(tmp_path):
    """``export --queued``: a campaign's runs (those its done jobs made), not the checks trained by
    hand in the same database, which a plain export of the profile takes as well."""
    from capctl import queue
    from capctl.config import load_matrix
    from capctl.store.db import Store

    d = tmp_path / "results"
    _ok(_cli(d, "train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate"))  # a check, by hand
    st = Store(f"sqlite:///{d / 'capctl.db'}", d)
    try:
        queue.add_job(st, "evaluate", "1", "evaluate pd exp 1", {"exp": "1", "profile": "smoke", "controller": "pd"})
        assert queue.work(st, load_matrix(), worker="t", poll_s=0.05) == 1
    finally:
        st.dispose()
    out = tmp_path / "campaign"
    r = _ok(_cli(d, "export", "--out", str(out), "--queued", "--profile", "smoke"))
    assert "1 run(s) added" in r.output, r.output
    assert _q(out, "select kind, name from runs") == [("evaluation", "exp01__eval__pd")]
    everything = tmp_path / "everything"
    _ok(_cli(d, "export", "--out", str(everything), "--profile", "smoke"))
    assert sorted(k for (k,) in _q(everything, "select kind from runs")) == ["evaluation", "expert"]
    line = _one_line_error(_cli(d, "export", "--out", str(tmp_path / "x"), "--queued", "--run", "1"))
    assert "--queued" in line and not (tmp_path / "x").exists()
    line = _one_line_error(_cli(d, "export", "--out", str(tmp_path / "y"), "--queued", "--exp", "2"))
    assert "no finished run made by the queue" in line and not (tmp_path / "y").exists(), line


def test_bad_input_exits_2_with_one_line(source, tmp_path):
    assert "no such bundle directory" in _one_line_error(_cli(tmp_path / "r", "import", str(tmp_path / "nope")))
    (tmp_path / "empty").mkdir()
    assert "not a capctl bundle" in _one_line_error(_cli(tmp_path / "r", "import", str(tmp_path / "empty")))
    (tmp_path / "f.txt").write_text("x")
    assert "is a file" in _one_line_error(_cli(tmp_path / "r", "import", str(tmp_path / "f.txt")))
    assert not (tmp_path / "r").exists()  # nothing was created for a bundle that is not one
    assert "run 999 is not in" in _one_line_error(_cli(source, "export", "--out", str(tmp_path / "o"),
                                                       "--run", "999"))
    failed = _q(source, "select id from runs where status='failed'")
    if failed:
        assert "only finished runs" in _one_line_error(_cli(source, "export", "--out", str(tmp_path / "o"),
                                                            "--run", str(failed[0][0])))
    assert "no finished run" in _one_line_error(_cli(source, "export", "--out", str(tmp_path / "o"),
                                                     "--profile", "paper"))
    assert not (tmp_path / "o").exists()
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    assert "not a capctl bundle" in _one_line_error(_cli(source, "export", "--out", str(tmp_path / "busy")))
    assert "comma-separated" in _one_line_error(_cli(source, "export", "--out", str(tmp_path / "o"),
                                                     "--run", "a"))


# ------------------------------------------------------------------------------------ PostgreSQL
def test_sqlite_bundle_into_postgres(full, pg_url, tmp_path):
    from capctl.store.db import Store

    files = tmp_path / "pg-results"
    r = _ok(_cli(files, "import", str(full), "--db", pg_url))
    assert "6 run(s) added" in r.output
    r = _ok(_cli(files, "import", str(full), "--db", pg_url))
    assert "0 run(s) added" in r.output and "6 already there" in r.output
    r = _ok(CliRunner().invoke(app, ["--results", str(files), "--db", pg_url, "report", "--table", "2", "--paper",
                                     "--profile", "smoke"]))
    assert "expert" in r.output and "learner" in r.output
    st = Store(pg_url, results_dir=files)
    try:
        from capctl.store import repo

        runs = repo.list_runs(st)
        assert sorted(x.kind for x in runs) == ["evaluation", "evaluation", "evaluation", "expert", "learner",
                                                "rollout"]
        for x in runs:
            for a in repo.artifacts_of(st, x.id):
                repo.verified_artifact_path(st, a)
    finally:
        st.dispose()
