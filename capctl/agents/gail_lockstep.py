"""Several GAIL-SAC learners in one process: their generators trained in lockstep, networks stacked.

N GAIL learners (:class:`~capctl.agents.gail.GailLearner`, each built by ``build_gail`` as for a
single run: its own env, demonstrations, discriminator, replay buffer and seed) play their GAIL
rounds together. In a round every generator takes ``gen_train_timesteps`` environment steps, each
followed by one SAC gradient step, all runs' updates stacked as
:class:`~capctl.agents.lockstep.LockstepSAC` stacks experts' (the per-operation overhead of a
64-sample update paid once for N); then each learner's discriminator trains on its own, as in a
single run. The discriminators stay separate: four updates per 2000 generator steps, and the
relabeling of each sampled batch is one small reward-net pass per run (``docs/benchmarks.md``
measures what they cost).

What makes a learner compute what it computes alone:

* its batch is relabeled with *its* discriminator's current processed reward (LearnerSAC's
  ``batch_rewards``, which LockstepSAC calls for each run's rows);
* the generator's draws (action noise, actor noise, batch indices) come from the run's private
  streams (:class:`~capctl.agents.lockstep.RunRNG`), captured right after its learner was built;
* imitation's discriminator draws from the *global* torch and numpy generators (its DataLoader's
  shuffle, its generator buffer's ``np.random.randint``), where a single run's generator draws
  too: one stream per generator, shared by both halves. :func:`run_streams` makes the run's
  private streams the global ones for its discriminator's turn and takes them back after, so each
  run draws one sequence, in the single run's order;
* the generator's weights are synced into its SB3 model before its discriminator trains (imitation
  evaluates the policy's log-probabilities of the discriminator's batch; GAIL's logits ignore them);
* a learner does a round only when the whole round fits its budget (the single run's loop,
  ``capctl.pipeline``); learners with fewer rounds left stop while the others go on.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch as th

from capctl.agents.gail import GailLearner
from capctl.agents.generators import LearnerSAC
from capctl.agents.lockstep import LockstepSAC, RunRNG

__all__ = ["LockstepGAIL", "run_streams"]


@contextlib.contextmanager
def run_streams(rng: RunRNG) -> Iterator[None]:
    """``rng``'s streams as the process's global torch and numpy generators for the block; what the
    block drew is written back into ``rng``, and the global generators are restored."""
    outer_torch, outer_numpy = th.get_rng_state(), np.random.get_state()
    th.set_rng_state(rng.torch.get_state())
    np.random.set_state(rng.numpy.get_state())
    try:
        yield
    finally:
        rng.torch.set_state(th.get_rng_state())
        rng.numpy.set_state(np.random.get_state())
        th.set_rng_state(outer_torch)
        np.random.set_state(outer_numpy)


class LockstepGAIL:
    """Train N GAIL-SAC learners in lockstep (see the module docstring).

    ``learners[i]`` comes from ``build_gail(..., trainer="lean")`` (and, to resume, has its checkpoint
    loaded); ``totals[i]`` is its budget in generator steps; ``rngs[i]`` its streams
    (:func:`~capctl.agents.lockstep.capture_rng` right after ``build_gail`` returned gives a learner
    the draws its single run would take next, fresh or resumed).
    """

    def __init__(self, learners: Sequence[GailLearner], totals: Sequence[int], rngs: Sequence[RunRNG]) -> None:
        if not learners:
            raise ValueError("no learners")
        if len(learners) != len(totals) or len(learners) != len(rngs):
            raise ValueError("one budget and one set of streams per learner")
        if not all(isinstance(g.gen, LearnerSAC) for g in learners):
            raise ValueError("lockstep trains GAIL learners with the lean SAC generator (LearnerSAC) only")
        rounds = {g.trainer.gen_train_timesteps for g in learners}
        if len(rounds) != 1:
            raise ValueError(f"lockstep learners must share gen_train_timesteps (found {sorted(rounds)})")
        self.learners = list(learners)
        self.totals = [int(t) for t in totals]
        self.per_round = rounds.pop()
        self.lock = LockstepSAC([g.gen for g in self.learners], self.totals, list(rngs))

    def _round_fits(self, i: int) -> bool:
        return self.learners[i].gen.num_timesteps + self.per_round <= self.totals[i]

    def learn(self, on_episode: Sequence[Callable[[int, dict[str, float]], None] | None] | None = None,
              on_round: Callable[[int, int, dict[str, float]], None] | None = None,
              on_progress: Callable[[int], None] | None = None) -> None:
        """Play rounds until no learner's next round fits its budget.

        ``on_episode[i](step, metrics)``: learner i's finished training episodes (its true env reward
        and length, as a single run's ``_TrueRewardCallback`` reports them); ``on_round(i, step,
        stats)``: after learner i's discriminator updates (its ``disc/*`` means; its SB3 model is
        synced, so a checkpoint can be saved from it); ``on_progress(steps)``: all generators' steps.
        """
        on_episode = list(on_episode) if on_episode is not None else [None] * len(self.learners)
        t_progress = 0.0
        while True:
            active = [i for i in range(len(self.learners)) if self._round_fits(i)]
            if not active:
                break
            for i in active:  # what each round's gen.learn() does first (private: SB3 has no public split)
                self.learners[i].gen._setup_learn(self.per_round, None, reset_num_timesteps=False,
                                                  tb_log_name="gail-lockstep", progress_bar=False)
            for _ in range(self.per_round):
                for i, infos in zip(active, self.lock.step(active)):
                    if on_episode[i] is not None:
                        _report_episodes(on_episode[i], int(self.learners[i].gen.num_timesteps), infos)
                if on_progress is not None and time.monotonic() - t_progress > 0.2:
                    t_progress = time.monotonic()
                    on_progress(sum(int(g.gen.num_timesteps) for g in self.learners))
            self.lock.sync(active)
            for i in active:
                with run_streams(self.lock.runs[i].rng):
                    stats = self.learners[i].train_discriminator()
                if on_round is not None:
                    on_round(i, int(self.learners[i].gen.num_timesteps), stats)
        self.lock.sync()


def _report_episodes(on_episode: Callable[[int, dict[str, float]], None], step: int, infos) -> None:
    for info in infos:
        ep = info.get("episode")
        if ep is not None:
            on_episode(step, {"train/true_episode_reward": float(ep["r"]), "train/episode_length": float(ep["l"])})
