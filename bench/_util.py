"""Shared helpers for the benchmarks in ``bench/``.

Importing this module pins the BLAS / OpenMP thread pools to one thread (the variables must be
set before numpy is first imported, so import ``_util`` before numpy), and puts the repository
root on ``sys.path`` so that ``python bench/<script>.py`` works from a plain checkout.
"""

from __future__ import annotations

import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS"):
    os.environ.setdefault(_var, "1")

import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Mapping  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

__all__ = ["REPO_ROOT", "exp1_sac", "limit_torch_threads", "time_once", "median_time", "interleaved",
           "result_line", "machine_line", "abba", "report_pair"]


def limit_torch_threads() -> None:
    """``torch.set_num_threads(1)`` if torch has been imported (by the code being measured)."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # only settable before any inter-op work has started
            pass


def exp1_sac():
    """Experiment 1's env spec and the paper's SAC preset from the repository's matrix, torch on one
    thread: what the SAC trainer benchmarks train."""
    import torch

    from capctl.config import load_matrix

    torch.set_num_threads(1)
    m = load_matrix(REPO_ROOT / "experiments.toml")
    return m.env_spec("1"), m.algorithm("sac")


def time_once(fn: Callable[[], object]) -> float:
    """Wall-clock seconds of one call of ``fn``."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def median_time(fn: Callable[[], object], repeats: int = 5, setup: Callable[[], object] | None = None) -> float:
    """Median wall-clock seconds of ``repeats`` calls of ``fn`` (``setup`` runs untimed before each)."""
    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        times.append(time_once(fn))
    return statistics.median(times)


def interleaved(fns: Mapping[str, Callable[[], object]], repeats: int = 5,
                setups: Mapping[str, Callable[[], object]] | None = None) -> dict[str, list[float]]:
    """Time each of ``fns`` ``repeats`` times, alternating between them (A B C A B C ...).

    Interleaving spreads any drift of the machine (frequency scaling, a noisy neighbour) over
    every candidate instead of charging it to whichever ran last. ``setups[name]`` runs untimed
    before each timed call of ``fns[name]``. Returns the list of seconds per name.
    """
    setups = setups or {}
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            if name in setups:
                setups[name]()
            out[name].append(time_once(fn))
    return out


def abba(fns: Mapping[str, Callable[[], object]], repeats: int,
         timer: Callable[[Callable[[], object]], Any] = time_once) -> dict[str, list]:
    """Time two candidates in ABBA order (A B, B A, A B, ...) so that drift of the machine cancels.
    ``timer(fn)`` measures one call (default: wall-clock seconds)."""
    (a, fa), (b, fb) = fns.items()
    out: dict[str, list] = {a: [], b: []}
    for i in range(repeats):
        for name, fn in ([(a, fa), (b, fb)] if i % 2 == 0 else [(b, fb), (a, fa)]):
            out[name].append(timer(fn))
    return out


def rotated(fns: Mapping[str, Callable[[], object]], repeats: int,
            timer: Callable[[Callable[[], object]], Any] = time_once) -> dict[str, list]:
    """Time several candidates, each repeat in the order rotated by one (A B C, B C A, C A B, ...)."""
    items = list(fns.items())
    out: dict[str, list] = {name: [] for name, _ in items}
    for i in range(repeats):
        for name, fn in items[i % len(items):] + items[:i % len(items)]:
            out[name].append(timer(fn))
    return out


def report_pair(label: str, times: Mapping[str, list[float]], steps: int, target: float) -> bool:
    """Print each side's repeats and the result line for ``abba`` timings: (baseline, candidate) order."""
    for name, ts in times.items():
        print(f"  {name:7s} per repeat (s): " + " ".join(f"{t:.2f}" for t in ts))
    (base, tb), (cand, tc) = times.items()
    return result_line(label, steps / statistics.median(tc), steps / statistics.median(tb), target)


def result_line(name: str, rate: float, baseline_rate: float, target: float, unit: str = "steps/s") -> bool:
    """Print ``name: X steps/s vs baseline Y steps/s, ratio R (must be >= TARGET): PASS/FAIL``.

    Returns whether it passed. The scripts exit 0 either way: a benchmark is a measurement.
    """
    ratio = rate / baseline_rate
    ok = ratio >= target
    print(f"{name}: {rate:,.0f} {unit} vs baseline {baseline_rate:,.0f} {unit}, "
          f"ratio {ratio:.3f} (must be >= {target:g}): {'PASS' if ok else 'FAIL'}", flush=True)
    return ok


def machine_line() -> str:
    """One line naming the machine and the versions that matter for the timings."""
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import mujoco
    import numpy

    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (f"machine: {ncpu} CPUs ({cpu}), python {platform.python_version()}, "
            f"mujoco {mujoco.__version__}, numpy {numpy.__version__}")
