"""Errors shown as one line, without a traceback: the CLI's edge (``capctl.cli.app``) turns each into
its message and its ``exit_code``: 2 for bad input (:class:`UserError`), 1 for a run or a report that
failed (:class:`CapctlError` itself)."""

from __future__ import annotations


class CapctlError(Exception):
    """Base class of errors shown to the user as one line, without a traceback; as itself, a failure
    (a run, a check, a missing artifact): exit code 1."""

    exit_code = 1


class RunTakenOver(CapctlError):
    """A run this process was training was resumed by another process (its job was handed back while
    this one was paused or cut off): this process stops writing to it, and leaves its row alone."""


class UserError(CapctlError):
    """Bad input: a wrong option, an unknown experiment, an invalid config file."""

    exit_code = 2


class TrainingElsewhere(UserError):
    """A training refused because a live run of its config is training in another process (one
    config trains in one run at a time). A queue worker leaves such a job queued, its attempt not
    counted, and comes back to it later: the run it waits for is the run the job would make."""

    def __init__(self, message: str, run_id: int) -> None:
        super().__init__(message)
        self.run_id = run_id


class ConfigError(UserError):
    """``experiments.toml`` (or keyword overrides) failed validation."""
