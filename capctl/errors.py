"""Errors that are the user's to fix; the CLI turns them into one message and exit code 2."""

from __future__ import annotations


class CapctlError(Exception):
    """Base class of errors shown to the user as one line, without a traceback."""

    exit_code = 1


class UserError(CapctlError):
    """Bad input: a wrong option, an unknown experiment, an invalid config file."""

    exit_code = 2


class ConfigError(UserError):
    """``experiments.toml`` (or keyword overrides) failed validation."""
