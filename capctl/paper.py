"""The paper's rules, in one place: which experiments each table, ablation and figure covers.

Zhang, Peng & Bai, *Imitation Learning for Satellite Attitude Control under Unknown Perturbations*.
The queue (what to run) and the reports (what to show) both read these, so a run the queue makes
is a run a report asks for, and no report asks for a run the queue never makes
(``tests/test_paper_rules.py``). Experiments are matrix keys (``"11:1e-2"`` is a variant of 11).
Plain data: no torch, no database, no TOML.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["PAPER_TABLES", "LEARNER_EXPERIMENTS", "ABLATIONS", "Ablation", "FIGURE_GROUPS", "EXPERT_ABLATIONS",
           "LEARNER_ABLATIONS"]

#: Table n -> the experiments of its rows (learner and expert each), in the paper's order.
PAPER_TABLES: dict[int, tuple[str, ...]] = {2: ("1",), 3: ("8",), 4: ("2", "3", "4"), 5: ("5", "6", "7"),
                                            6: ("10", "11")}

#: The experiments that get a GAIL learner (section "GAIL Algorithm": 9, 12, 13 and 14 are left
#: out because their experts cannot handle them). Experiment 11's learner is that of its default
#: variant (the drift level its Table 6 row works at); the other drift levels get experts only.
LEARNER_EXPERIMENTS: tuple[str, ...] = ("1", "2", "3", "4", "5", "6", "7", "8", "10", "11")


class Ablation(NamedTuple):
    """One of the paper's ablations: the experiments it covers, what it compares, where."""

    experiments: tuple[str, ...]
    what: str
    where: str


#: Appendix C ablates the expert, Appendix D the learner. Which experiments each covers is read off
#: the appendices' figures: DDPG over the single failures (2-4), 8, the failures with misalignment
#: (5-7) and the gyro noise and constant-bias cases (10, 9); the previous reward over the same and
#: the baseline (its first figure, labelled fig:baseline(p), is experiment 1). Appendix D has one
#: figure of training curves and does not say which experiment: capctl uses experiment 1.
ABLATIONS: dict[str, Ablation] = {
    "algo": Ablation(("2", "3", "4", "5", "6", "7", "8", "9", "10"), "SAC vs DDPG expert (refined reward)",
                     "Appendix C, 'Removing the SAC Algorithm'"),
    "reward": Ablation(("1", "2", "3", "4", "5", "6", "7", "8", "9", "10"),
                       "refined vs previous reward (SAC expert)", "Appendix C, 'Removing the Refined Reward Function'"),
    "learner": Ablation(("1",), "GAIL with a SAC vs a PPO generator",
                        "Appendix D (the paper does not say which experiment; capctl uses 1)"),
    "expert-buffer": Ablation(("1",), "GAIL-SAC with all vs fewer expert transitions (--expert-buffer)",
                              "Appendix D (the paper does not say which experiment, nor the smaller size; "
                              "capctl uses 1 and [imitation] ablation_expert_buffer)"),
}
EXPERT_ABLATIONS = ("algo", "reward")
LEARNER_ABLATIONS = ("learner", "expert-buffer")

#: --exp-group name -> (experiments, the caption of the paper's figure of their alpha(t) traces).
FIGURE_GROUPS: dict[str, tuple[tuple[str, ...], str]] = {
    "single-failure": (("2", "3", "4"), "Single Torque Failure"),
    "failure-misalignment": (("5", "6", "7"), "Single Torque Failure and Constant Attitude Misalignment"),
    "two-failures": (("12", "13", "14"), "Two Torque Failures"),
    "gyro": (("10", "9"), "Gyroscope Noise Error and Gyroscope Constant Error"),
    "gyro-drift": (("11:1e-2", "11:1e-3", "11"), "Gyroscope Drift Errors"),
}
