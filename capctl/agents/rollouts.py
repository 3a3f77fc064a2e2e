"""Demonstrations: an env as the imitation library wants it, a policy's rollouts with their stats
(imitation's ``rollout``), saved in imitation's own format and read back as transitions.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from imitation.data import rollout as im_rollout
from imitation.data import serialize
from imitation.data.types import TrajectoryWithRew, Transitions
from imitation.data.wrappers import RolloutInfoWrapper
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from capctl.agents.experts import FreshInfoVecEnv
from capctl.sim.env import CapstoneAttitudeEnv
from capctl.sim.spec import SimSpec

try:  # the datasets library prints a progress bar for every save; capctl has its own
    import datasets

    datasets.disable_progress_bars()
except ImportError:  # pragma: no cover
    pass

__all__ = ["RolloutStats", "make_venv", "generate_rollouts", "save_rollouts", "load_transitions", "subset"]


def make_venv(spec: SimSpec, seed: int, fresh_infos: bool = False) -> DummyVecEnv:
    """One env: task -> Monitor (true env reward per episode) -> RolloutInfoWrapper, vectorized;
    ``fresh_infos``: in the lean trainers' ``FreshInfoVecEnv`` (no deepcopy of the step infos, which
    the env builds afresh every step)."""
    cls = FreshInfoVecEnv if fresh_infos else DummyVecEnv
    venv = cls([lambda: RolloutInfoWrapper(Monitor(CapstoneAttitudeEnv(spec=spec)))])
    venv.seed(seed)
    return venv


@dataclass(frozen=True)
class RolloutStats:
    episodes: int
    transitions: int
    mean_return: float
    mean_length: float
    mean_duty_cycle: float  # fraction of steps with the true pointing error <= 10 deg


def generate_rollouts(policy: Callable[[np.ndarray], np.ndarray], spec: SimSpec, *, seed: int,
                      episodes: int | None = None, timesteps: int | None = None
                      ) -> tuple[list[TrajectoryWithRew], RolloutStats]:
    """Roll out a (deterministic) policy with imitation's ``rollout``; stats from the true state."""
    venv = make_venv(spec, seed)
    try:
        trajs = im_rollout.rollout(
            lambda obs, state, episode_start: (policy(obs), None), venv,
            im_rollout.make_sample_until(min_timesteps=timesteps, min_episodes=episodes),
            rng=np.random.default_rng(seed), unwrap=True, exclude_infos=False, verbose=False)
    finally:
        venv.close()
    if episodes is not None and timesteps is None:
        trajs = trajs[:episodes]
    in_beam = [np.mean([i["pointing_error_deg"] <= 10.0 for i in t.infos]) for t in trajs]
    stats = RolloutStats(episodes=len(trajs), transitions=int(sum(len(t) for t in trajs)),
                         mean_return=float(np.mean([t.rews.sum() for t in trajs])),
                         mean_length=float(np.mean([len(t) for t in trajs])),
                         mean_duty_cycle=float(np.mean(in_beam)))
    return [dataclasses.replace(t, infos=None) for t in trajs], stats


def save_rollouts(trajs: Sequence[TrajectoryWithRew], path: Path) -> None:
    """imitation's own format (``imitation.data.serialize``: a HuggingFace dataset directory),
    written beside ``path`` and renamed into place: ``path`` holds the whole dataset or nothing,
    so a reader never sees half of one (a killed write leaves only ``<name>.partial``)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)  # left by a write that was killed
    serialize.save(tmp, trajs)
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)


def load_transitions(path: Path, expert_buffer: int | None = None, seed: int = 0) -> Transitions:
    """The demonstrations as transitions; ``expert_buffer`` keeps that many, drawn at random."""
    trans = im_rollout.flatten_trajectories(serialize.load(path))
    if expert_buffer is not None and expert_buffer < len(trans):
        idx = np.sort(np.random.default_rng(seed).choice(len(trans), size=expert_buffer, replace=False))
        trans = subset(trans, idx)
    return trans


def subset(trans: Transitions, idx: np.ndarray) -> Transitions:
    """The transitions at ``idx`` (imitation's ``Transitions`` takes only ints and slices)."""
    return Transitions(obs=trans.obs[idx], acts=trans.acts[idx], infos=trans.infos[idx],
                       next_obs=trans.next_obs[idx], dones=trans.dones[idx])
