"""The paper's tables from the results database, as pandas DataFrames; rendered for the terminal,
Markdown, LaTeX or CSV.

Pure functions of the store and the experiment matrix: nothing is written, nothing is trained,
and neither torch nor MuJoCo is imported (reports run on a laptop against a copy of the
database). Every number is a mean over the evaluation's initial states of the rows of
``eval_results``; with several seeds, the mean over seeds and the sample standard deviation.

Which runs make a row, and what is missing: :mod:`capctl.report.catalog`; rendering:
:mod:`capctl.report.render`. Every name callers use is importable from here, as before.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Container, Iterable, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from capctl.config import Matrix
from capctl.errors import CapctlError, UserError
from capctl.paper import ABLATIONS, LEARNER_EXPERIMENTS, PAPER_TABLES
from capctl.report.catalog import (
    DEFAULT_PROFILE,
    EXPERT,
    LEARNER,
    METRICS,
    PD,
    Catalog,
    Missing,
    NothingToReport,
    Role,
    by_why,
    reports_at,
)
from capctl.report.render import FORMATS, missing_lines, render, rich_table
from capctl.store.db import Store
from capctl.store.queries import EvalMeans, RunRow

__all__ = [
    "METRICS", "PAPER_TABLES", "ABLATIONS", "FORMATS", "Missing", "NothingToReport", "Role", "Catalog",
    "paper_table", "table1", "baseline_table", "ablation_table", "render", "rich_table", "missing_lines",
    "paper_values", "ablation_roles", "resolve_profile", "suggested_buffer", "check_table", "LEARNER_EXPERIMENTS",
    "EXPERT", "LEARNER", "PD", "DEFAULT_PROFILE", "reports_at", "report_missing",
]

PAPER_TOML = Path(__file__).with_name("paper.toml")


def ablation_roles(kind: str) -> list[Role]:
    if kind == "algo":
        return [Role("SAC expert", "expert"), Role("DDPG expert", "expert", algo="ddpg")]
    if kind == "reward":
        return [Role("refined reward", "expert"), Role("previous reward", "expert", reward="previous")]
    if kind == "learner":
        return [Role("GAIL-SAC", "learner"), Role("GAIL-PPO", "learner", learner="ppo")]
    if kind == "expert-buffer":
        return [Role("all expert transitions", "learner")]
    raise UserError(f"unknown ablation {kind!r}; known: {', '.join(ABLATIONS)}")



def resolve_profile(cat: Catalog, profile: str | None) -> tuple[str, str]:
    """(profile, how it was chosen, for the title)."""
    if profile is not None:
        cat.matrix.profile(profile)  # a clear error for an unknown one
        return profile, f"profile {profile}"
    prof, ev = cat.default_profile()
    if ev is None:
        return prof, f"profile {prof} (the default: no finished evaluation in the database names a profile)"
    return prof, f"profile {prof} (that of the newest finished evaluation, run {ev})"


def _row(cat: Catalog, exp: str, role: Role, used: list[tuple[RunRow, RunRow]],
         marked: Container[int] = ()) -> dict[str, Any]:
    """A table row of ``used`` ([(run, its evaluation)], one per seed); a run id in ``marked`` (a
    stand-in, :meth:`Catalog.stand_ins`) is written with a ``*``."""
    means: list[EvalMeans] = [cat.means[ev.id] for _, ev in used]
    row: dict[str, Any] = {"exp": exp, "row": role.label}
    n = len(means)
    for m in METRICS:
        vals = [e.means[m] for e in means]
        mu = sum(vals) / n
        row[m] = mu
        row[f"{m} std"] = (math.sqrt(sum((v - mu) ** 2 for v in vals) / (n - 1)) if n > 1 else math.nan)
    row["n_seeds"] = n
    ts = sorted({float(h) for _, ev in used if (h := cat.spec(ev).horizon_s) is not None})
    row["T (s)"] = ts[0] if len(ts) == 1 else " ".join(f"{t:g}" for t in ts)
    row["runs"] = (" ".join(f"{r.id}{'*' if r.id in marked else ''}" for r, _ in used)
                   if used and used[0][0].kind != "evaluation" else "-")
    row["evals"] = " ".join(str(ev.id) for _, ev in used)
    return row


def _frame(rows: list[dict[str, Any]], *, title: str, name: str, profile: str, missing: list[Missing],
           notes: Iterable[str] = ()) -> pd.DataFrame:
    cols = ["exp", "row"]
    for m in METRICS:
        cols += [m, f"{m} std"]
    cols += ["n_seeds", "T (s)", "runs", "evals"]
    df = pd.DataFrame(rows, columns=cols)
    if df.empty or df[[f"{m} std" for m in METRICS]].isna().all().all():
        df = df.drop(columns=[f"{m} std" for m in METRICS])  # one seed everywhere: no std to show
    df["n_seeds"] = df["n_seeds"].astype(int)
    df.attrs.update(title=title, name=name, profile=profile, missing=list(missing), notes=list(notes))
    return df


def _build(cat: Catalog, plan: list[tuple[str, list[Role]]], profile: str) -> tuple[list[dict], list[Missing]]:
    rows, missing = [], []
    for exp, roles in plan:
        cat.matrix.experiment(exp)
        for role in roles:
            used, miss = cat.select(role, exp, profile)
            missing += miss
            if used:
                rows.append(_row(cat, exp, role, used, {r.id for r in cat.stand_ins(role, exp, profile)}))
    return rows, missing


def _invalid_notes(cat: Catalog, plan: list[tuple[str, list[Role]]]) -> list[str]:
    """A note naming the runs of these experiments that no row may take (Catalog.invalid)."""
    exps = {exp for exp, _ in plan}
    notes = []
    ids = [r.id for r in cat.invalid if r.exp_key in exps]
    if ids:
        notes.append(f"left out: {len(ids)} run(s) recorded with the pre-fix misalignment frame, invalid "
                     "(docs/model.md): " + " ".join(map(str, ids[:20])) + (" ..." if len(ids) > 20 else ""))
    bad = [(r, why) for r, why in cat.unreadable if r.exp_key in exps]
    if bad:
        notes.append(f"left out: {len(bad)} run(s) whose recorded config this capctl cannot read: "
                     + " ".join(str(r.id) for r, _ in bad[:20]) + (" ..." if len(bad) > 20 else "")
                     + f" (run {bad[0][0].id}: {bad[0][1]})")
    return notes


def _left_out_notes(cat: Catalog, plan: list[tuple[str, list[Role]]], profile: str) -> list[str]:
    """A note per row that left finished runs of its role out, and why (Catalog.left_out)."""
    notes = []
    for exp, roles in plan:
        for role in roles:
            stand = cat.stand_ins(role, exp, profile)
            if stand:
                notes.append(f"experiment {exp}, {role.label}: run(s) {' '.join(f'{r.id}*' for r in stand)} stand in "
                             f"for the missing learner of profile {profile}'s learner_selection "
                             f"({cat.learner_selection(profile)}): trained before it, they hand on their final weights")
            for why, ids in by_why(cat.left_out(role, exp, profile)).items():
                notes.append(f"experiment {exp}, {role.label}: left out run(s) {' '.join(map(str, ids))} ({why})")
    return notes


def _catalog(store: Store | Catalog, matrix: Matrix) -> Catalog:
    return store if isinstance(store, Catalog) else Catalog(store, matrix)


def paper_values() -> dict[str, Any]:
    """paper.toml: {"source": ..., "tables": {n: ...}, "rows": {(table, exp, role): {metric: value}}}."""
    with open(PAPER_TOML, "rb") as f:
        raw = tomllib.load(f)
    rows = {}
    for r in raw["row"]:
        rows[(int(r["table"]), str(r["exp"]), r["role"])] = {
            "RMS": float(r["rms"]), "duty cycle": float(r["duty_cycle"]), "max": float(r["max"]),
            "min": float(r["min"])}
    return {"source": raw["source"], "tables": {int(k): v for k, v in raw["tables"].items()}, "rows": rows}


def check_table(n: int) -> None:
    """A clear error for a table the paper does not have (or capctl does not compute)."""
    if n != 1 and n not in PAPER_TABLES:
        raise UserError(f"there is no table {n}: the paper's tables are 1 (the perturbation matrix) and 2-6 "
                        "(learner vs expert); its Table 7 (SAC hyperparameters) is the algorithms.sac table of "
                        "experiments.toml")


def paper_table(store: Store | Catalog, matrix: Matrix, n: int, profile: str | None = None,
                paper: bool = False) -> pd.DataFrame:
    """Table ``n`` (2-6) of the paper: learner and expert per experiment, measured (and published)."""
    check_table(n)
    if n == 1:
        return table1(matrix)
    cat = _catalog(store, matrix)
    prof, how = resolve_profile(cat, profile)
    pv = paper_values()
    meta = pv["tables"][n]
    plan = [(exp, [LEARNER, EXPERT]) for exp in PAPER_TABLES[n]]
    rows, missing = _build(cat, plan, prof)
    title = f"Table {n}: {meta['caption']} ({meta['label']}), {how}"
    notes = ["mean over the six initial states" + ("; mean and sample std over seeds" if any(
        r["n_seeds"] > 1 for r in rows) else "") + "; RMS, max, min in deg"]
    df = _frame(rows, title=title, name=f"table{n}", profile=prof, missing=missing,
                notes=notes + _invalid_notes(cat, plan) + _left_out_notes(cat, plan, prof))
    if paper:
        df = _with_paper(df, n, pv)
        src = pv["source"]
        df.attrs["notes"].append(f"paper: {src['title']}, {', '.join(src['authors'])}, {meta['label']}; "
                                 "diff = measured - paper")
    return df


def _with_paper(df: pd.DataFrame, n: int, pv: dict[str, Any]) -> pd.DataFrame:
    attrs = dict(df.attrs)
    out = df.copy()
    for m in METRICS:
        pub = [pv["rows"].get((n, str(e), r), {}).get(m, math.nan) for e, r in zip(out["exp"], out["row"])]
        at = out.columns.get_loc(f"{m} std" if f"{m} std" in out.columns else m) + 1
        out.insert(at, f"{m} paper", pub)
        out.insert(at + 1, f"{m} diff", out[m] - out[f"{m} paper"])
    out.attrs.update(attrs)
    return out


def table1(matrix: Matrix) -> pd.DataFrame:
    """Table 1: the perturbation matrix of experiments.toml (with the presets' parameters)."""
    rows = []
    for e in matrix.experiments:
        details = []
        for name in e.perturbations:
            p = matrix.perturbations[name]
            params = ", ".join(f"{k}={v}" for k, v in p.params)
            details.append(f"{name}: {p.kind}({params})")
        rows.append({"exp": e.key, "description": e.description,
                     "perturbations": " + ".join(e.perturbations) or "-", "presets": "; ".join(details) or "-",
                     "paper timesteps": e.timesteps, "T (s)": e.eval_horizon_s})
    df = pd.DataFrame(rows)
    df.attrs.update(title=f"Table 1: List of Perturbation Experiments (tab:PerExperiment), {matrix.path.name}",
                    name="table1", profile=None, missing=[], notes=[])
    return df


def baseline_table(store: Store | Catalog, matrix: Matrix, profile: str | None = None,
                   exps: Sequence[str] | None = None) -> pd.DataFrame:
    """PD controller vs SAC expert vs GAIL-SAC learner for every experiment of the matrix."""
    cat = _catalog(store, matrix)
    prof, how = resolve_profile(cat, profile)
    keys = list(exps) if exps else [e.key for e in matrix.experiments]
    plan = [(key, [PD, EXPERT] + ([LEARNER] if key in LEARNER_EXPERIMENTS else []))
            for key in (matrix.experiment(k).key for k in keys)]
    rows, missing = _build(cat, plan, prof)
    notes = ["mean over the six initial states; RMS, max, min in deg",
             "learners only for the paper's GAIL experiments (" + ", ".join(LEARNER_EXPERIMENTS) + ")"]
    return _frame(rows, title=f"Baseline: PD controller vs SAC expert vs GAIL-SAC learner, {how}", name="baseline",
                  profile=prof, missing=missing,
                  notes=notes + _invalid_notes(cat, plan) + _left_out_notes(cat, plan, prof))


def ablation_table(store: Store | Catalog, matrix: Matrix, kind: str, profile: str | None = None,
                   exps: Sequence[str] | None = None) -> pd.DataFrame:
    """One of the paper's ablations: ``algo``, ``reward``, ``learner`` or ``expert-buffer``."""
    roles = ablation_roles(kind)
    cat = _catalog(store, matrix)
    prof, how = resolve_profile(cat, profile)
    default_exps, what, where = ABLATIONS[kind]
    keys = [matrix.experiment(k).key for k in (exps or default_exps)]
    plan, extra_missing = [], []
    for exp in keys:
        rs = list(roles)
        if kind == "expert-buffer":
            ks = sorted({s.expert_buffer for r in cat.runs
                         if r.kind == "learner" and r.exp_key == exp and r.profile == prof
                         and (s := cat.spec(r)).method == "gail" and s.learner == "sac"
                         and s.expert_buffer is not None})
            rs += [Role(f"{k} expert transitions", "learner", expert_buffer=int(k)) for k in ks]
            if not ks:
                k = suggested_buffer(cat, exp, prof)
                extra_missing.append(Missing(exp, "fewer expert transitions",
                                             f"no GAIL-SAC learner with --expert-buffer (profile {prof})",
                                             (f"capctl imitate --exp {exp} --expert-buffer {k} --profile {prof}",),
                                             Role(f"{k} expert transitions", "learner", expert_buffer=k)))
        plan.append((exp, rs))
    rows, missing = _build(cat, plan, prof)
    return _frame(rows, title=f"Ablation {kind}: {what} ({where}), {how}", name=f"ablation-{kind}", profile=prof,
                  missing=missing + extra_missing,
                  notes=["mean over the six initial states; RMS, max, min in deg"] + _invalid_notes(cat, plan)
                  + _left_out_notes(cat, plan, prof))


def report_missing(store: Store | Catalog, matrix: Matrix, *, table: int | None = None, baseline: bool = False,
                   ablation: str | None = None, exps: Sequence[str] | None = None,
                   profile: str | None = None) -> tuple[str, list[Missing]]:
    """(profile, the runs missing) of one report, as ``capctl report`` selects it (``--table``,
    ``--baseline``, ``--ablation``, ``--exp``, ``--profile``; none: Tables 2-6, the baseline and every
    ablation), each once: what ``capctl queue --missing`` queues."""
    cat = _catalog(store, matrix)
    prof, _how = resolve_profile(cat, profile)
    if table is not None:
        frames = [paper_table(cat, matrix, table, profile=prof)]
    elif baseline:
        frames = [baseline_table(cat, matrix, profile=prof, exps=exps)]
    elif ablation is not None:
        frames = [ablation_table(cat, matrix, ablation, profile=prof, exps=exps)]
    else:
        frames = ([paper_table(cat, matrix, n, profile=prof) for n in sorted(PAPER_TABLES)]
                  + [baseline_table(cat, matrix, profile=prof, exps=exps)]
                  + [ablation_table(cat, matrix, k, profile=prof, exps=exps) for k in ABLATIONS])
    seen, out = set(), []
    for df in frames:
        for m in df.attrs["missing"]:
            r = m.role
            key = (m.exp, m.run_id, None if r is None else (r.kind, r.algo, r.reward, r.method, r.learner,
                                                            r.expert_buffer))
            if key not in seen:
                seen.add(key)
                out.append(m)
    return prof, out


def suggested_buffer(cat: Catalog, exp: str, profile: str) -> int:
    """The smaller expert buffer of the Appendix D ablation: ``[imitation] ablation_expert_buffer``
    (the size the queue uses; the paper gives none)."""
    try:
        return cat.matrix.imitation_for(profile).ablation_expert_buffer
    except CapctlError:  # a profile the database knows and the matrix no longer does
        return cat.matrix.imitation.ablation_expert_buffer
