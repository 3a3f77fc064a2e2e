"""What a report row without a finished run lacks: the reason and the ``capctl`` commands that make
it. Pure functions of the catalog; neither torch nor MuJoCo is imported."""

from __future__ import annotations

from typing import TYPE_CHECKING

from capctl.config import Matrix, gail_round_steps
from capctl.errors import CapctlError
from capctl.report.roles import Missing, Role
from capctl.store import queries
from capctl.store.queries import RunRow

if TYPE_CHECKING:
    from capctl.report.catalog import Catalog

__all__ = ["missing_run"]


def missing_run(cat: Catalog, role: Role, exp: str, profile: str, cands: list[RunRow]) -> Missing:
    """The :class:`Missing` of a row of ``role`` with no finished run among ``cands``: why, and the
    commands that make it (a resume where a run broke off, the stages before it where they are
    missing too)."""
    desc = role.describe(profile)
    running = [r for r in cands if r.status == "running"]
    broken = [r for r in cands if r.status in ("interrupted", "failed", "stale")]
    if role.kind == "expert":
        flags = _expert_flags(cat.matrix, role)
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
    flags = _imitate_flags(cat, role, exp, profile)
    if running:
        return Missing(exp, role.label, f"no finished {desc}: run {running[-1].id} is still running")
    if broken:
        r = broken[-1]
        seed = f" --seed {r.seed}" if r.seed else ""
        return Missing(exp, role.label, f"no finished {desc}: run {r.id} is {r.status}",
                       (f"capctl imitate --exp {exp}{flags}{seed} --profile {profile} --resume",), run_id=r.id)
    imitate = f"capctl imitate --exp {exp}{flags} --profile {profile}"
    rule = cat.learner_selection(profile)
    unselected = cat.stand_ins(role, exp, profile) or [
        r for r, _ in cat.left_out(role, exp, profile) if cat.selection_rule(r) != rule]
    if unselected:  # trained before the profile selected: its checkpoints make the row, where kept
        r = unselected[-1]
        why = f"no finished {desc} that selects its weights ({rule}): run {r.id} hands on its final weights"
        if queries.artifact_of(cat.store, r.id, "checkpoint") is not None:
            return Missing(exp, role.label, why + "; its checkpoints make it without training again",
                           (f"capctl runs select {r.id}",))
        return Missing(exp, role.label, why + " and its checkpoints are not here (a results bundle ships none): "
                                              "train it again", (imitate,))
    budget = cat.budget(exp, profile)
    expert = cat.newest_finished("expert", exp, lambda r: cat._sac_refined(r) and r.profile == profile
                                  and cat._off_budget(r, budget) is None)  # at the expert row's budget
    if expert is None:
        return Missing(exp, role.label, f"no finished {desc}, and no finished SAC expert (profile {profile}) "
                                        "to imitate",
                       (f"capctl train expert --exp {exp} --profile {profile}", f"capctl rollout --exp {exp}",
                        imitate))
    rollout = cat.newest_finished("rollout", exp)
    if rollout is not None and rollout.parent_run_id == expert.id:
        return Missing(exp, role.label, f"no finished {desc}", (imitate,))
    own = cat.newest_finished("rollout", exp, lambda r: r.parent_run_id == expert.id)
    if own is not None:  # imitate takes the newest rollout by default, which is another expert's
        return Missing(exp, role.label, f"no finished {desc}",
                       (imitate.replace(" --profile ", f" --rollout {own.id} --profile "),))
    newest = cat.newest_finished("expert", exp, cat._sac_refined)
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
    else:
        if role.learner != "sac":
            flags += f" --learner {role.learner}"
        algo = next((a for a in cat.matrix.algorithms.values() if a.kind == role.learner), None)
        budget = cat.budget(exp, profile)
        try:
            round_steps = gail_round_steps(algo, cat.matrix.imitation_for(profile)) if algo else None
        except CapctlError:  # a profile the matrix no longer has
            round_steps = None
        if budget is not None and round_steps is not None and budget < round_steps:
            flags += f" --timesteps {round_steps}"  # a budget must hold one GAIL round (PPO's: one rollout)
    if role.expert_buffer is not None:
        flags += f" --expert-buffer {role.expert_buffer}"
    return flags
