"""Rollouts, GAIL and BC, as they were imported before their split (every name callers use kept here).

* :mod:`capctl.agents.rollouts`: the env as imitation wants it, rollouts, saving and loading them;
* :mod:`capctl.agents.generators`: GAIL's SB3 generators (LeanSAC's update, SB3's SAC, PPO);
* :mod:`capctl.agents.gail`: GAIL around them (:class:`GailLearner`, :func:`build_gail`, checkpoints);
* :mod:`capctl.agents.bc`: behaviour cloning and its policy.

The private helpers are reachable here as before too (``from m import _x as _x``: a re-export; tests
use ``imitate._TrueRewardCallback``), and so is ``ReplayBufferRewardWrapper``. A class's module is
where it is defined now; none is named by module path in a saved file (SB3 zips name SB3's own
policy classes; BC and slim policies are weights only), and the old paths resolve through here.
capctl's own modules import from the new homes.
"""

from __future__ import annotations

from imitation.policies.replay_buffer_wrapper import ReplayBufferRewardWrapper as ReplayBufferRewardWrapper

from capctl.agents.bc import bc_policy, bc_policy_function, load_bc_policy, save_bc_policy, train_bc
from capctl.agents.gail import GAIL_TRAINERS, GailLearner, ProcessedReward, build_gail
from capctl.agents.gail import _as_float_tensor as _as_float_tensor
from capctl.agents.gail import _TrueRewardCallback as _TrueRewardCallback
from capctl.agents.generators import LearnerPPO, LearnerSAC, LearnerSB3SAC
from capctl.agents.generators import _GlobalProgress as _GlobalProgress
from capctl.agents.rollouts import (
    RolloutStats,
    generate_rollouts,
    load_transitions,
    make_venv,
    save_rollouts,
    subset,
)

__all__ = ["RolloutStats", "make_venv", "generate_rollouts", "save_rollouts", "load_transitions",
           "GailLearner", "build_gail", "train_bc", "save_bc_policy", "load_bc_policy", "LearnerSAC", "LearnerSB3SAC",
           "LearnerPPO", "GAIL_TRAINERS", "subset", "ProcessedReward", "bc_policy", "bc_policy_function"]
