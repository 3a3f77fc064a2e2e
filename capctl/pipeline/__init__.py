"""spec -> run -> store: the one place that joins the agents and the results database.

One module a stage, each importing only those before it:

- :mod:`~capctl.pipeline.runs`: what every stage shares (outcomes, :func:`start_run`, run
  directories, :class:`RunRecorder`, recorded configs back to specs);
- :mod:`~capctl.pipeline.weights`: a run's weights by step, loaded as a policy;
- :mod:`~capctl.pipeline.selection`: validation scores, their ranking, checkpoint curves;
- :mod:`~capctl.pipeline.experts`: expert runs, alone or in lockstep;
- :mod:`~capctl.pipeline.evaluation`: evaluation runs;
- :mod:`~capctl.pipeline.rollouts`: rollout runs (demonstrations);
- :mod:`~capctl.pipeline.gail`: a GAIL learner's rounds, checkpoints and resume;
- :mod:`~capctl.pipeline.learners`: GAIL and BC learner runs.

The names below are the pipeline's public face (``capctl.pipeline.train_expert`` and the rest, as
the CLI, the queue, the studies and the tests call them); the private ones imported ``as``
themselves are kept for the studies, tests and docs that reach them there.
"""

from capctl.config import env_spec_from_dict, env_spec_to_dict
from capctl.pipeline.evaluation import _row_dict as _row_dict
from capctl.pipeline.evaluation import evaluate, evaluation_config, evaluation_identity, stored_evaluation
from capctl.pipeline.experts import default_trainer, expert_config, train_expert, train_experts_lockstep
from capctl.pipeline.learner_weights import check_selectable, select_trained_learner
from capctl.pipeline.learners import (
    LEARNER_TRAINERS,
    default_learner_trainer,
    imitate,
    imitate_lockstep,
    learner_config,
    learner_identity,
)
from capctl.pipeline.resume import resume_args, resume_run
from capctl.pipeline.rollouts import rollout, rollout_config, rollout_identity
from capctl.pipeline.runs import (
    EvalOutcome,
    Progress,
    RunRecorder,
    TrainOutcome,
    run_dir,
    sigterm_as_interrupt,
    start_run,
    warn,
)
from capctl.pipeline.runs import _drop_artifacts_after as _drop_artifacts_after
from capctl.pipeline.selection import (
    checkpoint_curve,
    checkpoint_evaluations,
    profile_selection,
    rank_of,
    ranked,
    validate,
    validation_scores,
)
from capctl.pipeline.weights import _load_policy as _load_policy
from capctl.pipeline.weights import _load_weights as _load_weights
from capctl.pipeline.weights import model_candidates

__all__ = [
    "EvalOutcome", "LEARNER_TRAINERS", "Progress", "RunRecorder", "TrainOutcome", "checkpoint_curve",
    "checkpoint_evaluations", "default_learner_trainer", "default_trainer", "env_spec_from_dict", "env_spec_to_dict",
    "evaluate", "evaluation_config", "evaluation_identity", "expert_config", "imitate", "imitate_lockstep",
    "learner_config", "learner_identity", "model_candidates", "profile_selection", "rank_of", "ranked",
    "rollout", "rollout_config",
    "resume_args", "select_trained_learner", "check_selectable", "resume_run", "rollout_identity", "run_dir",
    "sigterm_as_interrupt",
    "start_run", "stored_evaluation", "train_expert", "train_experts_lockstep", "validate", "validation_scores", "warn",
]
