"""The queue makes exactly the runs the reports ask for (both read capctl.paper)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from capctl import paper, queue
from capctl.cli import app
from capctl.report import tables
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
