"""``capctl rollout`` and ``capctl imitate``: expert demonstrations and GAIL / BC learners."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capctl.cli._common import check_positive, evaluate_and_show, selection_note, split_items, with_globals
from capctl.cli.app import TENSORBOARD_HELP, app, console, int_list, matrix, store, tensorboard, with_progress
from capctl.errors import UserError
from capctl.runs import LOCKSTEP_GENERATOR


@app.command("rollout")
def rollout_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiment id")],
    run: Annotated[int | None, typer.Option("--run", "-r", help="expert run id (default: newest finished SAC "
                                                                   "expert of the experiment)")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="episodes to record")] = None,
    timesteps: Annotated[int | None, typer.Option("--timesteps", help="transitions to record (at least)")] = None,
    seed: Annotated[int, typer.Option("--seed", "-s")] = 0,
    force: Annotated[bool, typer.Option("--force", help="roll out again even if stored")] = False,
    controller: Annotated[str | None, typer.Option(
        "--controller", help="roll out a classical controller instead of an expert run: pd")] = None,
    profile: Annotated[str, typer.Option("--profile", "-p", help="with --controller: the env's profile")] = "quick",
    checkpoint: Annotated[int | None, typer.Option(
        "--checkpoint", help="roll out the expert's checkpoint at this step instead of its model")] = None,
) -> None:
    """Roll out a trained expert (deterministic) into imitation's trajectory format."""
    if episodes is not None and timesteps is not None:
        raise UserError("give --episodes or --timesteps, not both")
    check_positive("--episodes", episodes)
    check_positive("--timesteps", timesteps)
    if controller is not None and run is not None:
        raise UserError("give --run or --controller, not both")
    if checkpoint is not None and run is None:
        raise UserError("--checkpoint needs --run (the expert whose checkpoint to roll out)")
    m = matrix()
    m.experiment(exp)
    m.profile(profile)
    st = store()
    from capctl import pipeline
    from capctl.store import repo

    with console.status(f"rolling out the {controller or 'expert'}"):
        rid, stats, reused = pipeline.rollout(st, m, exp=exp, run_id=run, episodes=episodes,
                                              timesteps=timesteps, seed=seed, force=force,
                                              controller=controller, profile=profile, checkpoint=checkpoint)
    made = repo.get_run(st, rid).profile or profile  # an expert's rollouts are filed under its profile
    what = "stored rollout run" if reused else "rollout run"
    console.print(f"{what} {rid}: {stats['episodes']} episodes, {stats['transitions']:,} transitions, "
                  f"mean return {stats['mean_return']:.1f}, mean length {stats['mean_length']:.0f} steps, "
                  f"mean duty cycle {stats['mean_duty_cycle']:.3f}")
    # imitate finds an expert's rollouts by profile; a controller's only when named
    console.print("next: " + with_globals(f"capctl imitate --exp {exp} --profile {made}"
                                          + (f" --rollout {rid}" if controller else "")),
                  highlight=False, soft_wrap=True)


@app.command("imitate")
def imitate_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiment id; with --lockstep a comma-separated list "
                                                        "(1,2,3)")],
    method: Annotated[str, typer.Option("--method", help="gail (the paper) | bc (behaviour cloning)")] = "gail",
    learner: Annotated[str, typer.Option("--learner", help="GAIL generator: sac (the paper) | ppo (ablation)")
                       ] = "sac",
    expert_buffer: Annotated[int | None, typer.Option(
        "--expert-buffer", help="expert transitions the discriminator draws from (default: all)")] = None,
    seed: Annotated[int, typer.Option("--seed", "-s")] = 0,
    profile: Annotated[str, typer.Option("--profile", "-p", help="budget profile: paper | quick | smoke")] = "quick",
    timesteps: Annotated[int | None, typer.Option("--timesteps", help="override the profile's budget")] = None,
    rollout: Annotated[int | None, typer.Option("--rollout", help="rollout run id (default: newest)")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue the interrupted run of this config")] = False,
    force: Annotated[bool, typer.Option("--force", help="train again even if an identical run finished")] = False,
    evaluate: Annotated[bool, typer.Option("--evaluate/--no-evaluate", help="evaluate the learner afterwards")
                        ] = True,
    trainer: Annotated[str | None, typer.Option("--trainer", help="GAIL-SAC generator: lean-sb3adam (LeanSAC: "
                                                                   "SB3's SAC update with less overhead, SB3's "
                                                                   "per-tensor Adam: SB3's learner bit for bit; "
                                                                   "the default) | lean (LeanSAC with fused Adam) "
                                                                   "| sb3 (SB3's own SAC.train) | lockstep "
                                                                   "| lockstep-sb3adam (stacked, fused or "
                                                                   "SB3's Adam; with --lockstep too)")] = None,
    lockstep: Annotated[bool, typer.Option("--lockstep", help="train every --exp x --seeds GAIL-SAC learner in "
                                                              "one process, generators stacked (docs/lockstep.md)")
                        ] = False,
    seeds: Annotated[str | None, typer.Option("--seeds", help="with --lockstep: comma-separated seeds "
                                                              "(default: --seed)")] = None,
    tensorboard_dir: Annotated[Path | None, typer.Option("--tensorboard", metavar="DIR", help=TENSORBOARD_HELP)
                               ] = None,
) -> None:
    """Train a learner that imitates the experiment's expert rollouts, then evaluate it (several, with --lockstep)."""
    check_positive("--timesteps", timesteps)
    check_positive("--expert-buffer", expert_buffer)
    if method == "bc" and trainer is not None:
        raise UserError("--trainer is for GAIL learners' generators; BC trains with imitation's BC")
    with tensorboard(tensorboard_dir):
        outs = _imitate(exp, method, learner, expert_buffer, seed, seeds, profile, timesteps, rollout, resume,
                        force, trainer, lockstep)
    for who, out in outs:
        if out.status == "already-finished":
            console.print(f"{who}learner run {out.run_id} already trained this exact config; nothing to do (--force)")
        else:
            rate = f" at {out.steps_per_s:,.0f} steps/s" + (" per run" if who else "") if out.steps_per_s else ""
            console.print(f"{who}learner run {out.run_id} finished{rate}.{selection_note(out.selected)}")
    if evaluate:  # a store of its own, as capctl evaluate would open (the --tensorboard mirror is closed)
        m, st = matrix(), store()
        for _, out in outs:
            evaluate_and_show(st, m, run=out.run_id, profile=profile)


def _imitate(exp, method, learner, expert_buffer, seed, seeds, profile, timesteps, rollout, resume, force, trainer,
             lockstep) -> list:
    """``imitate``'s training: [(who, outcome)]."""
    m = matrix()
    if lockstep or "," in exp or seeds is not None:
        return _lockstep(m, exp, method, learner, expert_buffer, seed, seeds, profile, timesteps, rollout,
                         resume, force, trainer, lockstep)
    m.experiment(exp)
    m.profile(profile)
    st = store()
    from capctl import pipeline

    pipeline.learner_config(st, m, exp=exp, method=method, learner=learner, expert_buffer=expert_buffer,
                            seed=seed, profile=profile, timesteps=timesteps, rollout_run=rollout,
                            trainer=trainer)  # validate
    label = f"imitating exp {exp} / {method}" + (f"-{learner}" if method == "gail" else "")
    return [("", with_progress(label, lambda update: pipeline.imitate(
        st, m, exp=exp, method=method, learner=learner, expert_buffer=expert_buffer, seed=seed,
        profile=profile, timesteps=timesteps, rollout_run=rollout, resume=resume, force=force,
        progress=update, trainer=trainer)))]


def _lockstep(m, exp, method, learner, expert_buffer, seed, seeds, profile, timesteps, rollout, resume, force,
              trainer, lockstep):
    """``imitate --lockstep``: the GAIL-SAC learners of every --exp x --seeds pair in one process."""
    from capctl import pipeline

    if not lockstep:
        raise UserError("several experiments or --seeds train together only with --lockstep")
    if trainer is not None and trainer not in LOCKSTEP_GENERATOR:
        raise UserError("--lockstep trains with its own trainer: lockstep (fused Adam, the default) or "
                        f"lockstep-sb3adam (SB3's Adam), not {trainer!r}")
    trainer = trainer or "lockstep"
    if method != "gail" or learner != "sac":
        raise UserError("--lockstep trains GAIL-SAC learners (--method gail --learner sac)")
    exps = split_items(exp, "--exp")
    seed_list = int_list(",".join(split_items(seeds, "--seeds")), "--seeds") if seeds is not None else [seed]
    if rollout is not None and len(exps) > 1:
        raise UserError("--rollout names one experiment's rollouts: give one --exp with it")
    for e in exps:
        m.experiment(e)
    m.profile(profile)
    st = store()
    pairs = [(e, s) for e in exps for s in seed_list]
    learners = [{"exp": e, "seed": s, "expert_buffer": expert_buffer, "rollout_run": rollout} for e, s in pairs]
    for x in learners:  # validate every config before writing anything
        pipeline.learner_config(st, m, exp=x["exp"], method="gail", learner="sac", expert_buffer=expert_buffer,
                                seed=x["seed"], profile=profile, timesteps=timesteps, rollout_run=rollout,
                                trainer=trainer)
    outs = with_progress(f"imitating {len(pairs)} learners in lockstep / gail-sac", lambda update:
                         pipeline.imitate_lockstep(st, m, learners=learners, profile=profile, timesteps=timesteps,
                                                   resume=resume, force=force, progress=update, trainer=trainer))
    return [(f"exp {e} seed {s}: ", out) for (e, s), out in zip(pairs, outs)]
