"""capctl: learned attitude control of the CAPSTONE CubeSat under unknown perturbations.

Importing the package registers the gymnasium env ``capctl/CapstoneAttitude-v0``.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import gymnasium

try:
    __version__ = version("capctl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

ENV_ID = "capctl/CapstoneAttitude-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="capctl.config.env:experiment_env")

__all__ = ["ENV_ID", "__version__"]
