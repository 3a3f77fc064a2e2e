"""What a run records about where it ran: package versions, the CPU, git commit, host."""

from __future__ import annotations

import platform
import subprocess
from functools import cache
from importlib.metadata import PackageNotFoundError, version

from capctl.config import REPO_ROOT

PACKAGES = ("capctl", "torch", "stable-baselines3", "imitation", "gymnasium", "mujoco", "numpy", "sqlalchemy")


#: the widest vector extension, of these, that the CPU reports: numpy's and MuJoCo's kernels pick theirs by it
SIMD_LEVELS = ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd")


@cache
def package_versions() -> dict[str, str]:
    """The packages' versions, and the ``cpu`` (:func:`cpu`): the same versions on another CPU may
    differ in a result's last digits (``docs/bundles.md``, "Another CPU")."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    out["cpu"] = cpu()
    return out


@cache
def cpu() -> str:
    """The CPU a run ran on: model name, architecture and its widest vector extension (from
    ``/proc/cpuinfo`` where there is one), e.g. ``AMD EPYC, x86_64, avx512f``."""
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in ("model name", "hardware", "cpu model") and not model:
                    model = value.strip()
                elif key in ("flags", "features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    simd = next((s for s in SIMD_LEVELS if s in flags), None)
    return ", ".join(x for x in (model or platform.processor() or "unknown", platform.machine(), simd) if x)


@cache
def git_commit() -> str | None:
    """``HEAD`` of the source tree, with ``+dirty`` when it has uncommitted changes; None outside git.

    Read once per process (cached). The CLI reads it as it starts (``capctl.cli.app``), so a worker
    that runs for hours records the commit of the code it imported then, not the checkout's ``HEAD``
    at the time it records a run (session 20: an evaluation by a worker started on one commit
    recorded a commit made an hour later, while its code was the earlier one)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")
