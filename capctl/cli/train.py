"""``capctl train expert``: one SAC (or DDPG) expert, checkpointed and resumable."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capctl.cli._common import (
    check_positive,
    check_seed,
    evaluate_and_show,
    selection_note,
    split_items,
    with_globals,
)
from capctl.cli.app import TENSORBOARD_HELP, app, console, int_list, matrix, store, tensorboard, with_progress
from capctl.errors import UserError

train_app = typer.Typer(help="Train experts.", no_args_is_help=True)
app.add_typer(train_app, name="train")


@train_app.command("expert")
def expert_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiment id (e.g. 2, or 11:1e-3); with --lockstep "
                                                        "a comma-separated list (1,2,3)")],
    algo: Annotated[str, typer.Option("--algo", help="algorithm preset: sac | ddpg")] = "sac",
    reward: Annotated[str | None, typer.Option("--reward", help="reward preset: refined | previous")] = None,
    seed: Annotated[int, typer.Option("--seed", "-s", help="random seed")] = 0,
    profile: Annotated[str, typer.Option("--profile", "-p", help="budget profile: paper | quick | smoke")] = "quick",
    timesteps: Annotated[int | None, typer.Option("--timesteps", help="override the profile's budget")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue the interrupted run of this config")] = False,
    force: Annotated[bool, typer.Option("--force", help="train again even if an identical run finished")] = False,
    trainer: Annotated[str | None, typer.Option("--trainer", help="lean (the default: LeanSAC, SB3's SAC update "
                                                                   "with less overhead; for DDPG LeanDDPG, SB3's "
                                                                   "DDPG bit for bit) | sb3 (SB3's own train)")
                       ] = None,
    lockstep: Annotated[bool, typer.Option("--lockstep", help="train every --exp x --seeds run in one process, "
                                                              "networks stacked (docs/lockstep.md)")] = False,
    seeds: Annotated[str | None, typer.Option("--seeds", help="with --lockstep: comma-separated seeds "
                                                              "(default: --seed)")] = None,
    evaluate: Annotated[bool, typer.Option("--evaluate/--no-evaluate", help="evaluate the model it hands on over "
                                                                          "T afterwards, as capctl evaluate --run "
                                                                          "does")] = True,
    tensorboard_dir: Annotated[Path | None, typer.Option("--tensorboard", metavar="DIR", help=TENSORBOARD_HELP)
                               ] = None,
) -> None:
    """Train one expert on an experiment of experiments.toml (several, with --lockstep), then evaluate it."""
    check_positive("--timesteps", timesteps)
    check_seed("--seed", seed)
    with tensorboard(tensorboard_dir):
        _expert(exp, algo, reward, seed, profile, timesteps, resume, force, trainer, lockstep, seeds, evaluate)


def _expert(exp, algo, reward, seed, profile, timesteps, resume, force, trainer, lockstep, seeds, evaluate) -> None:
    """``train expert``'s work."""
    m = matrix()
    from capctl import pipeline

    if lockstep or "," in exp or seeds is not None:
        st, outs = _lockstep(m, exp, algo, reward, seed, seeds, profile, timesteps, resume, force, trainer,
                             lockstep, evaluate)
        if evaluate:
            for out in outs:
                evaluate_and_show(st, m, run=out.run_id, profile=profile)
        return

    pipeline.expert_config(m, exp, algo, reward, seed, profile, timesteps, trainer)  # validate before writing
    st = store()

    out = with_progress(f"training exp {exp} / {algo}", lambda update: pipeline.train_expert(
        st, m, exp=exp, algo=algo, reward=reward, seed=seed, profile=profile, timesteps=timesteps,
        resume=resume, force=force, progress=update, trainer=trainer))
    _say(out, evaluated=evaluate)
    if evaluate:
        evaluate_and_show(st, m, run=out.run_id, profile=profile)


def _say(out, who: str = "", per: str = "", evaluated: bool = False) -> None:
    """One line on a training outcome (``who``: which of several, ``per``: what its rate is per)."""
    if out.status == "already-finished":
        console.print(f"{who}run {out.run_id} already trained this exact config ({out.timesteps:,} steps); "
                      "nothing to do (--force to train again)")
    else:
        rate = f" at {out.steps_per_s:,.0f} steps/s{per}" if out.steps_per_s else ""
        which = selection_note(out.selected)
        then = "" if evaluated else " Evaluate it with: " + with_globals(f"capctl evaluate --run {out.run_id}")
        console.print(f"{who}run {out.run_id} finished: {out.timesteps:,} steps{rate}.{which}{then}",
                      soft_wrap=True)  # a command in a hint is never broken across lines


def _lockstep(m, exp, algo, reward, seed, seeds, profile, timesteps, resume, force, trainer, lockstep, evaluate):
    from capctl import pipeline

    if not lockstep:
        raise UserError("several experiments or --seeds train together only with --lockstep")
    if trainer is not None:
        raise UserError("--lockstep is its own trainer: leave --trainer out")
    exps = split_items(exp, "--exp")
    seed_list = int_list(",".join(split_items(seeds, "--seeds")), "--seeds") if seeds is not None else [seed]
    for s in seed_list:
        check_seed("--seeds" if seeds is not None else "--seed", s)
    for e in exps:  # validate every config before writing anything
        pipeline.expert_config(m, e, algo, reward, seed_list[0], profile, timesteps, "lockstep")
    st = store()
    pairs = [(e, s) for e in exps for s in seed_list]
    outs = with_progress(f"training {len(pairs)} experts in lockstep / {algo}", lambda update:
                         pipeline.train_experts_lockstep(st, m, pairs=pairs, algo=algo, reward=reward,
                                                         profile=profile, timesteps=timesteps, resume=resume,
                                                         force=force, progress=update))
    for (e, s), out in zip(pairs, outs):
        _say(out, f"exp {e} seed {s}: ", " per run", evaluated=evaluate)
    return st, outs
