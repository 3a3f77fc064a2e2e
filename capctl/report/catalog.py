"""Which runs fill which cell of a report: the database's runs read once, each with its typed spec
(:func:`capctl.runs.spec_of`), and the rules that pick a row's runs and say what is missing.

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

Pure functions of the store and the matrix; neither torch nor MuJoCo is imported.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from capctl.config import Matrix
from capctl.errors import CapctlError
from capctl.report.missing import missing_run
from capctl.report.roles import EXPERT, LEARNER, PD, Missing, NothingToReport, Role
from capctl.runs import ExpertSpec, RecordError, RunSpec, spec_of
from capctl.store import queries
from capctl.store.db import Store
from capctl.store.queries import RunRow

__all__ = ["METRICS", "DEFAULT_PROFILE", "NothingToReport", "Missing", "Role", "EXPERT", "LEARNER", "PD", "Catalog",
           "by_why", "reports_at"]

METRICS = tuple(queries.METRIC_COLUMNS.values())  # "RMS", "duty cycle", "max", "min"
DEFAULT_PROFILE = "quick"  # the CLI's default profile, when the database has no evaluation yet

# --------------------------------------------------------------------------------- the catalog
def _close(a: Any, b: Any) -> bool:
    try:
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9)
    except (TypeError, ValueError):
        return False


def by_why(left_out: list[tuple[RunRow, str]]) -> dict[str, list[int]]:
    """``{why: [run id, ...]}`` of :meth:`Catalog.left_out`, in its order: one clause per reason."""
    out: dict[str, list[int]] = {}
    for r, why in left_out:
        out.setdefault(why, []).append(r.id)
    return out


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
        # each run's typed spec; a run whose config does not read as its kind's spec (a newer
        # capctl's, or no run's) is left out of every row and listed for the notes
        self.specs: dict[int, RunSpec] = {}
        self.unreadable: list[tuple[RunRow, str]] = []
        for r in everything:
            try:
                self.specs[r.id] = spec_of(r.kind, r.config)
            except RecordError as exc:
                self.unreadable.append((r, str(exc)))
        # runs whose recorded env may never be simulated or reported (the pre-fix misalignment):
        # left out of every row, listed for the notes
        self.invalid = [r for r in everything if r.id in self.specs and self.specs[r.id].env.problem()]
        bad = {r.id for r in self.invalid}
        self.runs = [r for r in everything if r.id in self.specs and r.id not in bad]
        self.by_id = {r.id: r for r in self.runs}
        self.means = queries.eval_means(store)
        # by (evaluated run, policy_step): None for the run's own model, a step for the weights at
        # that step (``capctl evaluate --step``), which is never taken for the run's own
        self._rows: dict[tuple[Role, str, str], tuple[list[RunRow], list[tuple[RunRow, str]]]] = {}  # _row_runs
        self._evals: dict[tuple[int | None, int | None], list[RunRow]] = {}
        for r in self.runs:
            if r.kind == "evaluation" and r.status == "finished" and r.id in self.means:
                self._evals.setdefault((r.parent_run_id, self.specs[r.id].policy_step), []).append(r)
        for v in self._evals.values():
            v.sort(key=lambda r: -r.id)

    def spec(self, run: RunRow) -> RunSpec:
        """The typed spec of a run (:func:`capctl.runs.spec_of` of its recorded config)."""
        got = self.specs.get(run.id)
        return got if got is not None else spec_of(run.kind, run.config)

    def _sac_refined(self, run: RunRow | None) -> bool:
        """An expert of SAC and the refined reward (what the paper's learners imitate)."""
        s = self.spec(run) if run is not None else None
        return isinstance(s, ExpertSpec) and s.algo.kind == "sac" and s.reward == "refined"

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
        s = self.spec(run)
        if role.kind == "expert":
            return s.algo.kind == role.algo and s.reward == role.reward
        if s.method != role.method or s.expert_buffer != role.expert_buffer:
            return False
        if role.method == "gail" and s.learner != role.learner:
            return False
        if s.expert_controller is not None:  # imitates a classical controller: not a paper row
            return False
        ex = self.by_id.get(s.expert_run)  # the learner imitates a SAC expert of the refined reward
        return ex is None or self._sac_refined(ex)

    def candidates(self, role: Role, exp: str, profile: str) -> list[RunRow]:
        return [r for r in self.runs if self.matches(r, role, exp, profile)]

    def run_horizon(self, run: RunRow) -> float | None:
        """T of the env a run recorded (None where its record has none)."""
        return self.spec(run).env.eval_horizon_s

    def evaluations(self, run_id: int | None, step: int | None = None) -> list[RunRow]:
        """Finished evaluations (with results) of a run, newest first; ``None``: the baseline controllers'.
        With ``step``: those of its weights at that step instead of its own model."""
        return list(self._evals.get((run_id, step), []))

    def evaluation_at_t(self, run: RunRow, step: int | None = None) -> RunRow | None:
        """The newest finished evaluation of a run (with ``step``: of its weights at that step) at
        the run's own horizon T."""
        t = self.run_horizon(run)
        for ev in self.evaluations(run.id, step):
            if t is None or _close(self.spec(ev).horizon_s, t):
                return ev
        return None

    def pd_evaluations(self, exp: str) -> list[RunRow]:
        """The finished PD evaluations of an experiment, newest first, whatever their profile and T."""
        return [ev for ev in self.evaluations(None) if ev.exp_key == exp and self.spec(ev).controller == "pd"]

    def pd_evaluation(self, exp: str, profile: str) -> RunRow | None:
        """The newest PD evaluation at this profile's T: a controller has no training budget, so one
        evaluated under any profile (or none) counts for every profile whose T it was evaluated at."""
        t = self.horizon(exp, profile)
        return next((ev for ev in self.pd_evaluations(exp) if _close(self.spec(ev).horizon_s, t)), None)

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
                h = self.spec(other).horizon_s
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
                why += " (only at T = " + ", ".join(sorted({f"{float(self.spec(o).horizon_s):g} s"
                                                           for o in others})) + ")"
            missing.append(Missing(exp, role.label, why, (self.evaluate_command(r, profile),), role, r.id))
        if not finished:
            m = self.missing_run(role, exp, profile, cands)
            stand = [(r, ev) for r in self.stand_ins(role, exp, profile) if (ev := self.evaluation_at_t(r))]
            used += stand
            out = self.left_out(role, exp, profile)
            if stand:
                m = replace(m, reason=m.reason + "; standing in, marked *: run(s) "
                            + " ".join(str(r.id) for r, _ in stand) + " (their final weights)")
            if out:  # say why the finished runs there are do not count, so they are not taken for lost
                m = replace(m, reason=m.reason + "; left out: " + "; ".join(
                    f"run{'s' if len(ids) > 1 else ''} {' '.join(map(str, ids))} ({why})"
                    for why, ids in by_why(out).items()))
            missing.append(replace(m, role=role))
        return used, missing

    def finished_per_seed(self, role: Role, exp: str, profile: str) -> list[RunRow]:
        """The finished run of each seed that makes this row (its newest: :meth:`left_out` names others), by seed."""
        return sorted(self._row_runs(role, exp, profile)[0], key=lambda r: (r.seed is None, r.seed or 0))

    def left_out(self, role: Role, exp: str, profile: str) -> list[tuple[RunRow, str]]:
        """Finished runs of this row's role that the row leaves out, each with why:

        * an expert trained at another budget than the profile's for the experiment (a ``--timesteps``
          run: a measurement beside the row until experiments.toml makes that budget the profile's),
          and a learner of such an expert;
        * a learner whose generator computes another update than the row's newest learner: a row
          holds learners of one Adam (:attr:`capctl.runs.LearnerSpec.adam`), so seeds of SB3's update
          and of the fused kernel are never averaged into one mean (docs/imitation.md);
        * an older run of a seed (trained again under another trainer, say): one run per seed, the newest;
        * a learner that hands on other weights than its profile's ``learner_selection`` asks for,
          unless it stands in for the row (:meth:`stand_ins`).
        """
        stand = {r.id for r in self.stand_ins(role, exp, profile)}
        return [(r, why) for r, why in self._row_runs(role, exp, profile)[1] if r.id not in stand]

    def budget(self, exp: str, profile: str) -> int | None:
        """The expert budget the matrix gives an experiment under a profile (None: a profile the
        matrix no longer has)."""
        try:
            return self.matrix.budget(exp, profile)
        except CapctlError:
            return None

    def _off_budget(self, expert: RunRow | None, budget: int | None) -> int | None:
        """An expert's steps where they are not ``budget`` (the row's); None where they are, or where
        there is no expert run or no budget to hold it to."""
        if expert is None or budget is None or expert.kind != "expert":
            return None
        steps = self.spec(expert).total_timesteps
        return steps if steps != budget else None

    def _row_runs(self, role: Role, exp: str, profile: str) -> tuple[list[RunRow], list[tuple[RunRow, str]]]:
        """(the finished runs a row keeps, [(left out, why)]), once per row: the catalog never changes."""
        key = (role, exp, profile)
        return self._rows[key] if key in self._rows else self._rows.setdefault(key, self._split_row(*key))

    def stand_ins(self, role: Role, exp: str, profile: str) -> list[RunRow]:
        """The learners that stand in for a learner row while none of its profile's ``learner_selection``
        is finished: the runs the row would keep were the rule ``final`` (trained before the profile
        selected), by seed. The row shows them, marked ``*``, and stays missing (:meth:`select`)."""
        if role.kind != "learner" or self.learner_selection(profile) == "final" or self._row_runs(role, exp,
                                                                                                  profile)[0]:
            return []
        key = (role, exp, profile, "final")
        if key not in self._rows:
            self._rows[key] = self._split_row(role, exp, profile, rule="final")
        return sorted(self._rows[key][0], key=lambda r: (r.seed is None, r.seed or 0))

    def _split_row(self, role: Role, exp: str, profile: str, rule: str | None = None
                   ) -> tuple[list[RunRow], list[tuple[RunRow, str]]]:
        fin = [r for r in self.candidates(role, exp, profile) if r.status == "finished"]
        budget = self.budget(exp, profile)
        kept, out = [], []
        for r in fin:
            ex = r if role.kind == "expert" else self.by_id.get(getattr(self.spec(r), "expert_run", None))
            steps = self._off_budget(ex, budget)
            if steps is None:
                kept.append(r)
            elif ex is r:
                out.append((r, f"{steps:,} steps, not profile {profile}'s {budget:,} for this experiment"))
            else:
                out.append((r, f"imitates expert run {ex.id} of {steps:,} steps, not profile {profile}'s {budget:,}"))
        if role.kind == "learner":
            rule = rule or self.learner_selection(profile)
            out += [(r, f"hands on its {self.selection_rule(r)} weights, not its profile's {rule} ones "
                        "(learner_selection)") for r in kept if self.selection_rule(r) != rule]
            kept = [r for r in kept if self.selection_rule(r) == rule]
        if role.kind == "learner" and kept:
            adam = self.spec(kept[-1]).adam  # runs are oldest first: the newest learner's
            out += [(r, f"trainer {self.spec(r).trainer}: {self.spec(r).adam} Adam, not the newest learner's "
                        f"{adam} (a row holds one update)") for r in kept if self.spec(r).adam != adam]
            kept = [r for r in kept if self.spec(r).adam == adam]
        newest = {r.seed: r for r in kept}  # oldest first: the newest of each seed wins
        out += [(r, "an older run of its seed (the newest run of each seed makes the row)")
                for r in kept if newest[r.seed] is not r]
        kept = [r for r in kept if newest[r.seed] is r]
        out.sort(key=lambda x: x[0].id)
        return kept, out

    def learner_selection(self, profile: str) -> str:
        """The weights a learner of ``profile`` hands on (``learner_selection``; ``"final"`` for a
        profile the matrix no longer has, as every learner did before it was a field)."""
        try:
            return self.matrix.profile(profile).learner_selection
        except CapctlError:
            return "final"

    def selection_rule(self, run: RunRow) -> str:
        """The weights a learner hands on: ``"final"`` unless its config records a ``selection``."""
        sel = getattr(self.spec(run), "selection", None)
        return "final" if sel is None else sel.rule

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
        """What a row without a finished run lacks, and the commands that make it (:mod:`capctl.report.missing`)."""
        return missing_run(self, role, exp, profile, cands)
