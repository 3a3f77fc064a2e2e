"""The paper's tables from the results database, as pandas DataFrames; rendered for the terminal,
Markdown, LaTeX or CSV.

Pure functions of the store and the experiment matrix: nothing is written, nothing is trained,
and neither torch nor MuJoCo is imported (reports run on a laptop against a copy of the
database). Every number is a mean over the evaluation's initial states of the rows of
``eval_results``; with several seeds, the mean over seeds and the sample standard deviation.

Which runs make a row:

* **expert**: finished expert runs of the experiment and profile, algorithm SAC, reward
  ``refined`` (unless an ablation says otherwise);
* **learner**: finished learner runs, method GAIL, generator SAC, all expert transitions
  (``expert_buffer`` None), imitating a SAC / refined expert (unless an ablation says otherwise);
* **PD**: the newest finished evaluation of the PD controller at the profile's horizon T.

A run counts with the newest finished evaluation *at its own horizon T* (an evaluation made with
``--horizon`` or another profile's T is not mixed in); with several runs of one seed, the newest
finished one. A row whose runs are missing is not printed: the table's ``attrs["missing"]``
says which run is missing and the commands that make it.
"""

from __future__ import annotations

import io
import math
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd

from capctl.config import Matrix, recorded_env_problem
from capctl.errors import CapctlError, UserError
from capctl.paper import ABLATIONS, LEARNER_EXPERIMENTS, PAPER_TABLES
from capctl.store import queries
from capctl.store.db import Store
from capctl.store.queries import EvalMeans, RunRow

__all__ = [
    "METRICS", "PAPER_TABLES", "ABLATIONS", "FORMATS", "Missing", "NothingToReport", "Role", "Catalog",
    "paper_table", "table1", "baseline_table", "ablation_table", "render", "rich_table", "missing_lines",
    "paper_values", "resolve_profile", "suggested_buffer", "check_table", "LEARNER_EXPERIMENTS",
]

METRICS = tuple(queries.METRIC_COLUMNS.values())  # "RMS", "duty cycle", "max", "min"
PAPER_TOML = Path(__file__).with_name("paper.toml")
FORMATS = ("rich", "markdown", "latex", "csv")
DEFAULT_PROFILE = "quick"  # the CLI's default profile, when the database has no evaluation yet

class NothingToReport(CapctlError):
    """A table or figure none of whose runs exist yet: the missing list says what to run."""

    exit_code = 1

    def __init__(self, message: str, missing: Sequence[Missing] = ()) -> None:
        super().__init__(message)
        self.missing = list(missing)


@dataclass(frozen=True)
class Missing:
    """A run a table row needs that is not in the database, and the commands that make it."""

    exp: str
    row: str
    reason: str
    commands: tuple[str, ...] = ()
    role: Role | None = field(default=None, compare=False)  # what the row is (None: not a run of a role)
    #: the run the row has but cannot use yet: finished without an evaluation at T, or to resume
    run_id: int | None = field(default=None, compare=False)

    def __str__(self) -> str:
        text = f"experiment {self.exp}, {self.row}: {self.reason}"
        if self.commands:
            text += ": " + ", then ".join(self.commands)
        return text


@dataclass(frozen=True)
class Role:
    """What a row is: which runs of an experiment make it."""

    label: str
    kind: str  # "expert" | "learner" | "pd"
    algo: str = "sac"  # expert: the algorithm's kind
    reward: str = "refined"  # expert: the reward preset
    method: str = "gail"  # learner: gail | bc
    learner: str = "sac"  # learner: GAIL's generator
    expert_buffer: int | None = None  # learner: expert transitions (None = all)

    def describe(self, profile: str) -> str:
        if self.kind == "pd":
            return "PD controller evaluation"
        if self.kind == "expert":
            return f"{self.algo.upper()} expert (reward {self.reward}, profile {profile})"
        buf = "all expert transitions" if self.expert_buffer is None else f"{self.expert_buffer} expert transitions"
        what = f"GAIL-{self.learner.upper()} learner" if self.method == "gail" else f"{self.method.upper()} learner"
        return f"{what} ({buf}, profile {profile})"


EXPERT = Role("expert", "expert")
LEARNER = Role("learner", "learner")
PD = Role("PD", "pd")

def _ablation_roles(kind: str) -> list[Role]:
    if kind == "algo":
        return [Role("SAC expert", "expert"), Role("DDPG expert", "expert", algo="ddpg")]
    if kind == "reward":
        return [Role("refined reward", "expert"), Role("previous reward", "expert", reward="previous")]
    if kind == "learner":
        return [Role("GAIL-SAC", "learner"), Role("GAIL-PPO", "learner", learner="ppo")]
    if kind == "expert-buffer":
        return [Role("all expert transitions", "learner")]
    raise UserError(f"unknown ablation {kind!r}; known: {', '.join(ABLATIONS)}")


# --------------------------------------------------------------------------------- the catalog
def _close(a: Any, b: Any) -> bool:
    try:
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9)
    except (TypeError, ValueError):
        return False


def reports_at(matrix: Matrix, exp: str, horizon_s: Any) -> str:
    """Whose reports a controller's evaluation at ``horizon_s`` is a row of (every profile under which
    the experiment's T is that; a controller has no training budget): ``in the reports of profiles
    paper, quick``."""
    at = [p for p in matrix.profiles if _close(matrix.env_spec(exp, profile=p).eval_horizon_s, horizon_s)]
    if not at:
        return "in no profile's reports"
    return "in the reports of " + ("profile " if len(at) == 1 else "profiles ") + ", ".join(at)


class Catalog:
    """The database's runs and evaluation means, read once, and the row selection rules."""

    def __init__(self, store: Store, matrix: Matrix) -> None:
        self.store, self.matrix = store, matrix
        everything = queries.runs(store)
        # runs whose recorded env may never be simulated or reported (the pre-fix misalignment):
        # left out of every row, listed for the notes
        self.invalid = [r for r in everything if recorded_env_problem(r.config.get("env") or {})]
        bad = {r.id for r in self.invalid}
        self.runs = [r for r in everything if r.id not in bad]
        self.by_id = {r.id: r for r in self.runs}
        self.means = queries.eval_means(store)
        # by (evaluated run, policy_step): None for the run's own model, a step for the weights at
        # that step (``capctl evaluate --step``), which is never taken for the run's own
        self._evals: dict[tuple[int | None, int | None], list[RunRow]] = {}
        for r in self.runs:
            if r.kind == "evaluation" and r.status == "finished" and r.id in self.means:
                self._evals.setdefault((r.parent_run_id, r.config.get("policy_step")), []).append(r)
        for v in self._evals.values():
            v.sort(key=lambda r: -r.id)

    # ---- profile
    def default_profile(self) -> tuple[str, int | None]:
        """(profile of the newest finished evaluation, that evaluation's id); the CLI default if none."""
        for ev in sorted((r for r in self.runs if r.kind == "evaluation" and r.status == "finished"),
                         key=lambda r: -r.id):
            parent = self.by_id.get(ev.parent_run_id) if ev.parent_run_id is not None else None
            # the evaluated run's profile (an evaluation's own column records only its --profile flag)
            prof = (parent.profile if parent else None) or ev.profile
            if prof:
                return prof, ev.id
        return DEFAULT_PROFILE, None

    def horizon(self, exp: str, profile: str) -> float:
        """T of an experiment under a profile, as experiments.toml says now."""
        try:
            return float(self.matrix.env_spec(exp, profile=profile).eval_horizon_s)
        except CapctlError:  # a profile the database knows and the matrix no longer does
            return float(self.matrix.experiment(exp).eval_horizon_s)

    # ---- runs
    def matches(self, run: RunRow, role: Role, exp: str, profile: str) -> bool:
        if run.kind != role.kind or run.exp_key != exp or run.profile != profile:
            return False
        c = run.config
        if role.kind == "expert":
            return (c.get("algo") or {}).get("kind") == role.algo and c.get("reward") == role.reward
        if c.get("method") != role.method or c.get("expert_buffer") != role.expert_buffer:
            return False
        if role.method == "gail" and c.get("learner") != role.learner:
            return False
        if c.get("expert_controller") is not None:  # imitates a classical controller: not a paper row
            return False
        ex = self.by_id.get(c.get("expert_run"))  # the learner imitates a SAC expert of the refined reward
        return ex is None or ((ex.config.get("algo") or {}).get("kind") == "sac"
                              and ex.config.get("reward") == "refined")

    def candidates(self, role: Role, exp: str, profile: str) -> list[RunRow]:
        return [r for r in self.runs if self.matches(r, role, exp, profile)]

    @staticmethod
    def run_horizon(run: RunRow) -> float | None:
        h = (run.config.get("env") or {}).get("eval_horizon_s")
        return None if h is None else float(h)

    def evaluations(self, run_id: int | None, step: int | None = None) -> list[RunRow]:
        """Finished evaluations (with results) of a run, newest first; ``None``: the baseline controllers'.
        With ``step``: those of its weights at that step instead of its own model."""
        return list(self._evals.get((run_id, step), []))

    def evaluation_at_t(self, run: RunRow, step: int | None = None) -> RunRow | None:
        """The newest finished evaluation of a run (with ``step``: of its weights at that step) at
        the run's own horizon T."""
        t = self.run_horizon(run)
        for ev in self.evaluations(run.id, step):
            if t is None or _close(ev.config.get("horizon_s"), t):
                return ev
        return None

    def pd_evaluations(self, exp: str) -> list[RunRow]:
        """The finished PD evaluations of an experiment, newest first, whatever their profile and T."""
        return [ev for ev in self.evaluations(None) if ev.exp_key == exp and ev.config.get("controller") == "pd"]

    def pd_evaluation(self, exp: str, profile: str) -> RunRow | None:
        """The newest PD evaluation at this profile's T: a controller has no training budget, so one
        evaluated under any profile (or none) counts for every profile whose T it was evaluated at."""
        t = self.horizon(exp, profile)
        return next((ev for ev in self.pd_evaluations(exp) if _close(ev.config.get("horizon_s"), t)), None)


    def newest_finished(self, kind: str, exp: str, pred=lambda r: True) -> RunRow | None:
        rows = [r for r in self.runs if r.kind == kind and r.exp_key == exp and r.status == "finished" and pred(r)]
        return rows[-1] if rows else None

    # ---- selection
    def select(self, role: Role, exp: str, profile: str) -> tuple[list[tuple[RunRow, RunRow]], list[Missing]]:
        """([(run, its evaluation)] one per seed, [what is missing]) for one row."""
        if role.kind == "pd":
            ev = self.pd_evaluation(exp, profile)
            if ev is not None:
                return [(ev, ev)], []
            t = self.horizon(exp, profile)
            why = f"no finished PD evaluation at T = {t:g} s"
            other = next(iter(self.pd_evaluations(exp)), None)
            if other is not None:  # say where the one there is counts, so it is not taken for lost
                h = other.config.get("horizon_s")
                why += f" (run {other.id} is at T = {float(h):g} s: {reports_at(self.matrix, exp, h)})"
            return [], [Missing(exp, role.label, why,
                                (f"capctl evaluate --exp {exp} --controller pd --profile {profile}",), role)]
        cands = self.candidates(role, exp, profile)
        used, missing = [], []
        finished = self.finished_per_seed(role, exp, profile)
        for r in finished:
            seed = r.seed
            ev = self.evaluation_at_t(r)
            if ev is not None:
                used.append((r, ev))
                continue
            t = self.run_horizon(r)
            others = self.evaluations(r.id)
            why = f"{role.describe(profile)} run {r.id} (seed {seed}) has no finished evaluation"
            if t is not None:
                why += f" at its T = {t:g} s"
            if others:
                why += " (only at T = " + ", ".join(sorted({f"{float(o.config.get('horizon_s')):g} s"
                                                           for o in others})) + ")"
            missing.append(Missing(exp, role.label, why, (self.evaluate_command(r, profile),), role, r.id))
        if not finished:
            missing.append(replace(self.missing_run(role, exp, profile, cands), role=role))
        return used, missing

    def finished_per_seed(self, role: Role, exp: str, profile: str) -> list[RunRow]:
        """The newest finished run of each seed that makes this row, by seed."""
        per_seed: dict[int | None, RunRow] = {}
        for r in self.candidates(role, exp, profile):
            if r.status == "finished":
                per_seed[r.seed] = r  # runs are oldest first: the newest of each seed wins
        return [per_seed[s] for s in sorted(per_seed, key=lambda s: (s is None, s or 0))]

    def evaluate_command(self, run: RunRow, profile: str) -> str:
        """``capctl evaluate --run N --profile P``: the evaluation of a run at its own T (``--profile``
        left out where that profile's T is no longer the run's: it would evaluate at another T)."""
        cmd = f"capctl evaluate --run {run.id}"
        try:
            t = self.matrix.profile(profile).eval_horizon_s
        except CapctlError:  # a profile the database knows and the matrix no longer does
            return cmd
        own = self.run_horizon(run)
        if run.profile == profile and (t is None or own is None or _close(t, own)):
            cmd += f" --profile {profile}"
        return cmd

    def missing_run(self, role: Role, exp: str, profile: str, cands: list[RunRow]) -> Missing:
        desc = role.describe(profile)
        running = [r for r in cands if r.status == "running"]
        broken = [r for r in cands if r.status in ("interrupted", "failed", "stale")]
        if role.kind == "expert":
            flags = _expert_flags(self.matrix, role)
            if running:
                return Missing(exp, role.label, f"no finished {desc}: run {running[-1].id} is still running")
            if broken:  # train expert evaluates what it hands on: one command makes the row
                r = broken[-1]
                seed = f" --seed {r.seed}" if r.seed else ""
                return Missing(exp, role.label, f"no finished {desc}: run {r.id} is {r.status}",
                               (f"capctl train expert --exp {exp}{flags}{seed} --profile {profile} --resume",),
                               run_id=r.id)
            return Missing(exp, role.label, f"no finished {desc}",
                           (f"capctl train expert --exp {exp}{flags} --profile {profile}",))
        flags = _imitate_flags(self, role, exp, profile)
        if running:
            return Missing(exp, role.label, f"no finished {desc}: run {running[-1].id} is still running")
        if broken:
            r = broken[-1]
            seed = f" --seed {r.seed}" if r.seed else ""
            return Missing(exp, role.label, f"no finished {desc}: run {r.id} is {r.status}",
                           (f"capctl imitate --exp {exp}{flags}{seed} --profile {profile} --resume",), run_id=r.id)
        imitate = f"capctl imitate --exp {exp}{flags} --profile {profile}"
        sac_refined = lambda r: ((r.config.get("algo") or {}).get("kind") == "sac"
                                 and r.config.get("reward") == "refined")
        expert = self.newest_finished("expert", exp, lambda r: sac_refined(r) and r.profile == profile)
        if expert is None:
            return Missing(exp, role.label, f"no finished {desc}, and no finished SAC expert (profile {profile}) "
                                            "to imitate",
                           (f"capctl train expert --exp {exp} --profile {profile}", f"capctl rollout --exp {exp}",
                            imitate))
        rollout = self.newest_finished("rollout", exp)
        if rollout is not None and rollout.parent_run_id == expert.id:
            return Missing(exp, role.label, f"no finished {desc}", (imitate,))
        own = self.newest_finished("rollout", exp, lambda r: r.parent_run_id == expert.id)
        if own is not None:  # imitate takes the newest rollout by default, which is another expert's
            return Missing(exp, role.label, f"no finished {desc}",
                           (imitate.replace(" --profile ", f" --rollout {own.id} --profile "),))
        newest = self.newest_finished("expert", exp, sac_refined)
        ro = f"capctl rollout --exp {exp}" + ("" if newest is not None and newest.id == expert.id
                                               else f" --run {expert.id}")
        return Missing(exp, role.label, f"no finished {desc}, and no rollouts of expert run {expert.id}", (ro, imitate))


def _expert_flags(matrix: Matrix, role: Role) -> str:
    flags = ""
    if role.algo != "sac":
        name = next((n for n, a in matrix.algorithms.items() if a.kind == role.algo), role.algo)
        flags += f" --algo {name}"
    if role.reward != matrix.env.reward_name:
        flags += f" --reward {role.reward}"
    return flags


def _imitate_flags(cat: Catalog, role: Role, exp: str, profile: str) -> str:
    flags = ""
    if role.method != "gail":
        flags += f" --method {role.method}"
    elif role.learner != "sac":
        flags += f" --learner {role.learner}"
        ppo = next((a for a in cat.matrix.algorithms.values() if a.kind == role.learner), None)
        try:
            budget = cat.matrix.profile(profile).budget(cat.matrix.experiment(exp).timesteps)
        except CapctlError:
            budget = None
        if ppo is not None and budget is not None and budget < ppo.n_steps:
            flags += f" --timesteps {ppo.n_steps}"  # one PPO rollout is the smallest GAIL round
    if role.expert_buffer is not None:
        flags += f" --expert-buffer {role.expert_buffer}"
    return flags


# --------------------------------------------------------------------------------- building tables
def resolve_profile(cat: Catalog, profile: str | None) -> tuple[str, str]:
    """(profile, how it was chosen, for the title)."""
    if profile is not None:
        cat.matrix.profile(profile)  # a clear error for an unknown one
        return profile, f"profile {profile}"
    prof, ev = cat.default_profile()
    if ev is None:
        return prof, f"profile {prof} (the default: no finished evaluation in the database names a profile)"
    return prof, f"profile {prof} (that of the newest finished evaluation, run {ev})"


def _row(cat: Catalog, exp: str, role: Role, used: list[tuple[RunRow, RunRow]]) -> dict[str, Any]:
    means: list[EvalMeans] = [cat.means[ev.id] for _, ev in used]
    row: dict[str, Any] = {"exp": exp, "row": role.label}
    n = len(means)
    for m in METRICS:
        vals = [e.means[m] for e in means]
        mu = sum(vals) / n
        row[m] = mu
        row[f"{m} std"] = (math.sqrt(sum((v - mu) ** 2 for v in vals) / (n - 1)) if n > 1 else math.nan)
    row["n_seeds"] = n
    ts = sorted({float(ev.config.get("horizon_s")) for _, ev in used if ev.config.get("horizon_s") is not None})
    row["T (s)"] = ts[0] if len(ts) == 1 else " ".join(f"{t:g}" for t in ts)
    row["runs"] = " ".join(str(r.id) for r, _ in used) if used and used[0][0].kind != "evaluation" else "-"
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
                rows.append(_row(cat, exp, role, used))
    return rows, missing


def _invalid_notes(cat: Catalog, plan: list[tuple[str, list[Role]]]) -> list[str]:
    """A note naming the runs of these experiments that no row may take (Catalog.invalid)."""
    exps = {exp for exp, _ in plan}
    ids = [r.id for r in cat.invalid if r.exp_key in exps]
    if not ids:
        return []
    return [f"left out: {len(ids)} run(s) recorded with the pre-fix misalignment frame, invalid (docs/model.md): "
            + " ".join(map(str, ids[:20])) + (" ..." if len(ids) > 20 else "")]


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
                notes=notes + _invalid_notes(cat, plan))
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
                  profile=prof, missing=missing, notes=notes + _invalid_notes(cat, plan))


def ablation_table(store: Store | Catalog, matrix: Matrix, kind: str, profile: str | None = None,
                   exps: Sequence[str] | None = None) -> pd.DataFrame:
    """One of the paper's ablations: ``algo``, ``reward``, ``learner`` or ``expert-buffer``."""
    roles = _ablation_roles(kind)
    cat = _catalog(store, matrix)
    prof, how = resolve_profile(cat, profile)
    default_exps, what, where = ABLATIONS[kind]
    keys = [matrix.experiment(k).key for k in (exps or default_exps)]
    plan, extra_missing = [], []
    for exp in keys:
        rs = list(roles)
        if kind == "expert-buffer":
            ks = sorted({r.config.get("expert_buffer") for r in cat.runs
                         if r.kind == "learner" and r.exp_key == exp and r.profile == prof
                         and r.config.get("method") == "gail" and r.config.get("learner") == "sac"
                         and r.config.get("expert_buffer") is not None})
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
                  notes=["mean over the six initial states; RMS, max, min in deg"] + _invalid_notes(cat, plan))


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


# --------------------------------------------------------------------------------- rendering
_TEXT_COLUMNS = ("exp", "row", "description", "perturbations", "presets", "runs", "evals")


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _cells(df: pd.DataFrame, pm: str = "±") -> tuple[list[str], list[list[str]]]:
    """Display columns and cells: 4 decimals, signed diffs, mean ± std folded into one cell."""
    cols = [c for c in df.columns if not c.endswith(" std")]
    out = []
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if _is_num(v) and isinstance(v, float) and math.isnan(v):
                cells.append("-")
            elif c.endswith(" diff") and _is_num(v):
                cells.append(f"{v:+.4f}")
            elif c in METRICS or c.endswith(" paper"):
                s = r.get(f"{c} std", math.nan) if c in METRICS else math.nan
                cells.append(f"{v:.4f}" + (f" {pm} {s:.4f}" if _is_num(s) and not math.isnan(s) else ""))
            elif c == "T (s)" and _is_num(v):
                cells.append(f"{v:g}")
            elif c == "paper timesteps" and _is_num(v):
                cells.append(f"{int(v):,}")
            else:
                cells.append(str(v))
        out.append(cells)
    return cols, out


def missing_lines(df: pd.DataFrame) -> list[str]:
    return [str(m) for m in df.attrs.get("missing", [])]


def rich_table(df: pd.DataFrame):
    """A rich Table of a report frame (the title is the frame's).

    For the terminal the published value and the difference go under the measured one in the same
    cell, and the run and evaluation ids share a column, so that a ``--paper`` table fits 80 columns.
    """
    from rich import box
    from rich.table import Table
    from rich.text import Text

    cols, cells = _cells(df)
    paper = any(c.endswith(" paper") for c in cols)
    t = Table(title=df.attrs.get("title", ""), title_justify="left", box=box.SIMPLE_HEAD, collapse_padding=True,
              caption="each metric: measured / paper / measured - paper" if paper else None, caption_justify="left")
    idx = {c: i for i, c in enumerate(cols)}
    shown = [c for c in cols if not (c.endswith(" paper") or c.endswith(" diff") or c in ("runs", "evals"))]
    ids = "runs" in idx and "evals" in idx
    for c in shown:  # numbers never wrap nor get cut; the row label and the ids wrap at spaces
        text = c in _TEXT_COLUMNS and c != "exp"
        t.add_column("n" if c == "n_seeds" else c, justify="left" if c in _TEXT_COLUMNS else "right",
                     no_wrap=not text, overflow="fold")
    if ids:
        t.add_column("run/eval", justify="left", overflow="fold")
    for row in cells:
        out = []
        for c in shown:
            cell = Text(row[idx[c]].replace(" ± ", "\n± ") if c in METRICS else row[idx[c]])  # std: its own line
            if paper and c in METRICS:
                cell.append(f"\n{row[idx[c + ' paper']]}", style="dim")
                cell.append(f"\n{row[idx[c + ' diff']]}", style="dim italic")
            out.append(cell)
        if ids:
            runs, evals = row[idx["runs"]], row[idx["evals"]]
            out.append(Text(f"{runs}/{evals}" if " " not in runs + evals else f"{runs} / {evals}"))  # wraps at spaces
        t.add_row(*out)
    return t


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def _markdown(df: pd.DataFrame) -> str:
    cols, cells = _cells(df)
    lines = [f"**{_md_escape(df.attrs.get('title', ''))}**", ""] if df.attrs.get("title") else []
    align = ["---" if c in _TEXT_COLUMNS else "---:" for c in cols]
    lines.append("| " + " | ".join(_md_escape(c) for c in cols) + " |")
    lines.append("| " + " | ".join(align) + " |")
    for row in cells:
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    if not cells:
        lines.append("")
        lines.append("_No row yet: every run this table needs is missing._")
    for note in df.attrs.get("notes", []):
        lines += ["", f"_{_md_escape(note)}_"]
    miss = df.attrs.get("missing", [])
    if miss:
        lines += ["", "Missing runs:", ""]
        for m in miss:
            cmds = ", then ".join(f"`{c}`" for c in m.commands)
            lines.append(f"- experiment {m.exp}, {m.row}: {m.reason}" + (f": {cmds}" if cmds else ""))
    return "\n".join(lines) + "\n"


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                  "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def _tex(s: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in s)


def _latex(df: pd.DataFrame) -> str:
    cols, cells = _cells(df, pm="PLUSMINUS")
    spec = "|".join("l" if c in _TEXT_COLUMNS else "r" for c in cols)
    head = [_tex(c).replace("(deg)", r"($^\circ$)") for c in cols]
    lines = [r"\begin{table}[htb]", r"    \centering", rf"    \begin{{tabular}}{{{spec}}}", r"        \hline",
             "        " + " & ".join(head) + r" \\", r"        \hline"]
    for row in cells:
        lines.append("        " + " & ".join(_tex(c).replace("PLUSMINUS", r"$\pm$") for c in row) + r" \\")
    lines += [r"        \hline", r"    \end{tabular}"]
    if df.attrs.get("title"):
        lines.append(rf"    \caption{{{_tex(df.attrs['title'])}}}")
    if df.attrs.get("name"):
        lines.append(rf"    \label{{tab:capctl-{df.attrs['name']}}}")
    lines.append(r"\end{table}")
    for note in df.attrs.get("notes", []):
        lines.append(f"% {note}")
    for m in df.attrs.get("missing", []):
        lines.append(f"% missing: {m}")
    return "\n".join(lines) + "\n"


def render(df: pd.DataFrame, fmt: str = "rich") -> str:
    """The frame as text: ``rich`` (the terminal table, plain), ``markdown``, ``latex`` or ``csv``.

    Markdown and LaTeX carry the title, notes and the missing-run list (LaTeX as comments); CSV is
    the data only, full precision, one line per row, with the std columns where there are several seeds.
    """
    if fmt == "csv":
        return df.to_csv(index=False)
    if fmt == "markdown":
        return _markdown(df)
    if fmt == "latex":
        return _latex(df)
    if fmt == "rich":
        from rich.console import Console

        buf = io.StringIO()
        con = Console(file=buf, width=240, force_terminal=False, color_system=None)
        con.print(rich_table(df))
        for note in df.attrs.get("notes", []):
            con.print(note, highlight=False)
        for line in missing_lines(df):
            con.print(f"missing: {line}", highlight=False, soft_wrap=True)
        return buf.getvalue()
    raise UserError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
