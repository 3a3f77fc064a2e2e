"""A run's identity as typed values (:mod:`capctl.runs.specs`): what the pipeline records as a run's
config, and what the queue and the reports read back by attribute. No database, no torch."""

from capctl.runs.specs import (
    ADAM_OF_LEARNER_TRAINER,
    LOCKSTEP_GENERATOR,
    SPECS,
    EnvRecord,
    EvaluationSpec,
    ExpertSpec,
    LearnerSpec,
    RecordError,
    RolloutSpec,
    RunSpec,
    Selection,
    algo_record,
    imitation_record,
    spec_of,
)

__all__ = ["ADAM_OF_LEARNER_TRAINER", "LOCKSTEP_GENERATOR", "SPECS", "EnvRecord",
           "EvaluationSpec", "ExpertSpec", "LearnerSpec", "RecordError", "RolloutSpec",
           "RunSpec", "Selection", "algo_record", "imitation_record", "spec_of"]
