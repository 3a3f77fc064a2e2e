"""The queue makes exactly the runs the reports ask for (both read capctl.paper)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from capctl import paper, pipeline, queue
from capctl.cli import app
from capctl.config import load_matrix
from capctl.report import tables
from capctl.store import repo
from capctl.store.db import Store

pytestmark = pytest.mark.usefixtures("repo_cwd")


def _job_rows(store: Store) -> set[tuple]:
    """(exp, kind, ...) of every run a queued job makes that a report row is made of."""
    out = set()
    for j in queue.jobs(store):
        sp = j.spec
        if j.stage == "expert":
            algo = "ddpg" if sp["algo"] == "ddpg" else "sac"
            out.add((sp["exp"], "expert", algo, sp["reward"] or "refined"))
        elif j.stage == "imitate":
            out.add((sp["exp"], "learner", sp["learner"], sp["expert_buffer"]))
        elif j.stage == "evaluate" and sp.get("controller") == "pd":
            out.add((sp["exp"], "pd"))
    return out


def _report_rows(store: Store, matrix, profile: str) -> set[tuple]:
    """(exp, kind, ...) of every run the reports list as missing: Tables 2-6, the baseline, the ablations."""
    cat = tables.Catalog(store, matrix)
    frames = [tables.paper_table(cat, matrix, n, profile=profile) for n in sorted(paper.PAPER_TABLES)]
    frames.append(tables.baseline_table(cat, matrix, profile=profile))
    frames += [tables.ablation_table(cat, matrix, kind, profile=profile) for kind in paper.ABLATIONS]
    out = set()
    for df in frames:
        for miss in df.attrs["missing"]:
            r = miss.role
            assert r is not None, f"a missing run without its role: {miss}"
            if r.kind == "expert":
                out.add((miss.exp, "expert", r.algo, r.reward))
            elif r.kind == "learner":
                out.add((miss.exp, "learner", r.learner, r.expert_buffer))
            else:
                out.add((miss.exp, "pd"))
    return out


def test_queue_makes_exactly_the_runs_the_reports_ask_for(tmp_path, matrix):
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(results), "queue", "--exp", "all", "--ablations",
                                 "algo,reward,learner,expert-buffer", "--profile", "quick"])
    assert r.exit_code == 0, r.output
    store = Store(f"sqlite:///{results / 'capctl.db'}", results)
    made, asked = _job_rows(store), _report_rows(store, matrix, "quick")
    assert made == asked, f"queued, never reported: {sorted(made - asked)}; reported, never queued: " \
                          f"{sorted(asked - made)}"
    # the paper's rules as the queue applied them
    experts = {(e, a, rw) for e, k, *rest in made if k == "expert" for a, rw in [rest]}
    assert ("1", "sac", "previous") in experts and ("1", "ddpg", "refined") not in experts
    assert {e for e, a, rw in experts if a == "ddpg"} == set(paper.ABLATIONS["algo"].experiments)
    assert {e for e, a, rw in experts if rw == "previous"} == set(paper.ABLATIONS["reward"].experiments)
    assert {e for e, a, rw in experts if (a, rw) == ("sac", "refined")} == {e.key for e in matrix.experiments}
    learners = {(e, lr, b) for e, k, *rest in made if k == "learner" for lr, b in [rest]}
    assert {e for e, lr, b in learners if (lr, b) == ("sac", None)} == set(paper.LEARNER_EXPERIMENTS)
    buf = matrix.imitation_for("quick").ablation_expert_buffer
    assert {(e, lr, b) for e, lr, b in learners if (lr, b) != ("sac", None)} == {("1", "ppo", None), ("1", "sac", buf)}
    assert {e for e, k, *_ in made if k == "pd"} == {e.key for e in matrix.experiments}


def test_paper_tables_and_groups_name_matrix_experiments(matrix):
    keys = {e.key for e in matrix.experiments}
    named = set(paper.LEARNER_EXPERIMENTS) | {k for v in paper.PAPER_TABLES.values() for k in v}
    named |= {k for a in paper.ABLATIONS.values() for k in a.experiments}
    named |= {matrix.experiment(k).key for exps, _ in paper.FIGURE_GROUPS.values() for k in exps}
    assert named <= keys
    # every learner experiment is in a table of the paper, and every table row's experiment gets a learner
    assert {k for v in paper.PAPER_TABLES.values() for k in v} == set(paper.LEARNER_EXPERIMENTS)


# ------------------------------------------------------------------------------------ queue --missing
def test_queue_missing_queues_exactly_what_the_report_lacks(tmp_path):
    """After a PD evaluation and an unevaluated smoke expert, the baseline of experiment 1 lacks the
    expert's evaluation and a learner: the report's own ``queue --missing`` command, run as printed,
    queues an evaluation of that run and the learner's rollout, training and evaluation (its expert
    the finished run), nothing for the PD row; run again, nothing new."""
    import shlex

    results = tmp_path / "results"
    cli = lambda *a: CliRunner().invoke(app, ["--results", str(results), *a])
    for args in (["evaluate", "--exp", "1", "--controller", "pd", "--profile", "smoke", "--no-plot"],
                 ["train", "expert", "--exp", "1", "--profile", "smoke", "--no-evaluate"]):
        r = cli(*args)
        assert r.exit_code == 0, r.output
    st = Store(f"sqlite:///{results / 'capctl.db'}", results)
    expert = next(r for r in repo.list_runs(st) if r.kind == "expert")
    report = cli("report", "--baseline", "--exp", "1", "--profile", "smoke")
    assert report.exit_code == 0 and "2 runs missing" in report.output, report.output
    hint = report.output.split("`")[3]  # the summary's second command: the one that queues them
    assert hint == f"capctl --results {results} queue --missing --baseline --exp 1 --profile smoke", report.output
    for created in (5, 0):  # 5: four to run and the finished expert (added as done)
        r = CliRunner().invoke(app, shlex.split(hint)[1:])
        assert r.exit_code == 0, r.output
        assert f"2 run(s) missing (profile smoke): {created} new job(s) queued" in r.output, r.output
        jobs = queue.jobs(st)
        todo = sorted((j.stage, j.label) for j in jobs if j.status == "queued")
        assert todo == [("evaluate", f"evaluate expert run {expert.id}"),
                        ("evaluate", "evaluate gail-sac exp 1 seed 0 (lean-sb3adam)"),
                        ("imitate", "gail-sac exp 1 seed 0 (lean-sb3adam)"), ("rollout", "rollout exp 1 seed 0")], todo
        done = [(j.stage, j.run_id) for j in jobs if j.status == "done"]
        assert done == [("expert", expert.id)]  # the learner's expert: the finished run, not trained again
        assert all(j.spec.get("profile") in ("smoke", None) for j in jobs)
        named = next(j for j in jobs if j.label.startswith("evaluate expert run"))
        assert named.spec["run"] == expert.id and not named.spec.get("controller")
    st.dispose()


@pytest.mark.parametrize(("args", "msg"), [
    (["queue", "--table", "2"], "go with --missing"),
    (["queue", "--missing", "--table", "2", "--stages", "expert"], "leave --stages and --ablations out"),
    (["queue", "--missing", "--table", "2", "--baseline"], "at most one of"),
    (["queue", "--missing", "--table", "1"], "needs no run"),
    (["queue", "--missing", "--ablation", "nope"], "unknown ablation"),
])
def test_queue_missing_bad_input_exit_2_nothing_queued(tmp_path, args, msg):
    results = tmp_path / "results"
    r = CliRunner().invoke(app, ["--results", str(results), *args])
    assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output, r.output
    assert not (results / "capctl.db").exists()


def test_queue_missing_resumes_a_broken_sb3_expert_as_its_own_run(tmp_path):
    """A failed SAC expert of SB3's own trainer (which records no trainer) is resumed by the job of
    its own config: the job records ``sb3`` and makes the failed run's identity, not a new lean run."""
    results = tmp_path / "results"
    cli = lambda *a: CliRunner().invoke(app, ["--results", str(results), *a])
    r = cli("train", "expert", "--exp", "1", "--profile", "smoke", "--trainer", "sb3", "--no-evaluate")
    assert r.exit_code == 0, r.output
    st = Store(f"sqlite:///{results / 'capctl.db'}", results)
    (expert,) = [r for r in repo.list_runs(st) if r.kind == "expert"]
    assert "trainer" not in expert.config
    repo.end_run(st, expert.id, "failed", error="killed on purpose")
    r = cli("queue", "--missing", "--baseline", "--exp", "1", "--profile", "smoke")
    assert r.exit_code == 0, r.output
    # the expert row's job resumes the failed run (the learner row queues its own expert, lean)
    (job,) = [j for j in queue.jobs(st) if j.stage == "expert" and j.spec.get("trainer") == "sb3"]
    assert job.status == "queued"
    m = load_matrix()
    cfg = pipeline.expert_config(m, "1", "sac", None, job.spec["seed"], "smoke", None, trainer=job.spec["trainer"])
    assert repo.config_hash(cfg) == expert.config_hash  # the job resumes the failed run
    st.dispose()
