"""The ``capctl`` command line: a thin layer over the library.

Each command parses options and calls the library; a :class:`~capctl.errors.CapctlError` becomes
one line on stderr with exit code 2 (bad input) or 1 (failure), never a traceback, in one place: the
app's edge (``app._Edge``). Command modules import only ``app`` and ``_common``, never one another.
"""

from __future__ import annotations

from capctl.cli import bundle as _bundle  # noqa: E402,F401  (registers export, import)
from capctl.cli.app import app, main

__all__ = ["app", "main"]
