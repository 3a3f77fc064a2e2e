"""``capctl train expert``: one SAC (or DDPG) expert, checkpointed and resumable."""

from __future__ import annotations

from typing import Annotated

import typer

from capctl.cli.app import app, console, fail, matrix, store, with_progress
from capctl.errors import CapctlError

train_app = typer.Typer(help="Train experts.", no_args_is_help=True)
app.add_typer(train_app, name="train")


@train_app.command("expert")
def expert_cmd(
    exp: Annotated[str, typer.Option("--exp", "-e", help="experiment id (e.g. 2, or 11:1e-3)")],
    algo: Annotated[str, typer.Option("--algo", help="algorithm preset: sac | ddpg")] = "sac",
    reward: Annotated[str | None, typer.Option("--reward", help="reward preset: refined | previous")] = None,
    seed: Annotated[int, typer.Option("--seed", "-s", help="random seed")] = 0,
    profile: Annotated[str, typer.Option("--profile", "-p", help="budget profile: paper | quick | smoke")] = "quick",
    timesteps: Annotated[int | None, typer.Option("--timesteps", help="override the profile's budget")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue the interrupted run of this config")] = False,
    force: Annotated[bool, typer.Option("--force", help="train again even if an identical run finished")] = False,
    trainer: Annotated[str, typer.Option("--trainer", help="sb3 (SB3's SAC.train) | lean (LeanSAC: the same "
                                                            "update, less overhead; opt-in until issue 7's "
                                                            "learning-quality check)")] = "sb3",
) -> None:
    """Train one expert on an experiment of experiments.toml."""
    try:
        m = matrix()
        from capctl import pipeline

        pipeline.expert_config(m, exp, algo, reward, seed, profile, timesteps, trainer)  # validate before writing
        st = store()

        out = with_progress(f"training exp {exp} / {algo}", lambda update: pipeline.train_expert(
            st, m, exp=exp, algo=algo, reward=reward, seed=seed, profile=profile, timesteps=timesteps,
            resume=resume, force=force, progress=update, trainer=trainer))
    except CapctlError as exc:
        fail(exc)
    if out.status == "already-finished":
        console.print(f"run {out.run_id} already trained this exact config ({out.timesteps:,} steps); "
                      "nothing to do (--force to train again)")
    else:
        rate = f" at {out.steps_per_s:,.0f} steps/s" if out.steps_per_s else ""
        console.print(f"run {out.run_id} finished: {out.timesteps:,} steps{rate}. "
                      f"Evaluate it with: capctl evaluate --run {out.run_id}")
