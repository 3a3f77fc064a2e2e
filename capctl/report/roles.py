"""What a report row is: the role of its runs (expert, learner, PD, and an ablation's variants), what
a row lacks (:class:`Missing`, with the commands that make it), and the error of a report with no
row at all. Plain values; :mod:`capctl.report.catalog` picks the runs of each row.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from capctl.errors import CapctlError

__all__ = ["NothingToReport", "Missing", "Role", "EXPERT", "LEARNER", "PD"]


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
