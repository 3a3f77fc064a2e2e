"""``--tensorboard DIR``: a run's learning curve as TensorBoard scalars, as it is recorded.

Every point of a run's curve goes into the results database (``metrics``) in batches; with
``--tensorboard DIR`` the same points, as each batch is written, go through SB3's own logger
(``stable_baselines3.common.logger.configure(dir, ["tensorboard"])``) into one directory per run,
``DIR/run<ID>_<name>``: ``tensorboard --logdir DIR`` draws them while training runs, as for any SB3
run. The database stays the record; the event files are a view of it (nothing is read back).
"""

from __future__ import annotations

import os
from itertools import groupby
from pathlib import Path
from typing import Any

from capctl.errors import UserError

__all__ = ["TensorBoardMirror", "check_directory"]


def check_directory(directory: str | os.PathLike[str]) -> Path:
    """``DIR`` made (or there) and writable; one line (exit 2) otherwise, before anything trains."""
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise UserError(f"--tensorboard {d} is a file, not a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--tensorboard {d}: cannot create it: {exc.strerror}") from None
    if not os.access(d, os.W_OK):
        raise UserError(f"--tensorboard {d} is not writable")
    return d


class TensorBoardMirror:
    """A store's metric sink (``store.metric_sinks``): each batch of a run's points, step by step,
    recorded and dumped through the run's SB3 logger."""

    def __init__(self, store: Any, directory: str | os.PathLike[str]) -> None:
        self.store, self.directory = store, Path(directory)
        self._loggers: dict[int, Any] = {}
        self.dirs: dict[int, Path] = {}
        self.error: str | None = None  # why it stopped writing (the database has every point regardless)

    def _logger(self, run_id: int):
        lg = self._loggers.get(run_id)
        if lg is None:
            from stable_baselines3.common.logger import configure

            from capctl.store import repo

            d = self.directory / f"run{run_id}_{repo.get_run(self.store, run_id).name}"
            lg = self._loggers[run_id] = configure(str(d), ["tensorboard"])
            self.dirs[run_id] = d
        return lg

    def __call__(self, run_id: int, rows: list[tuple[int, str, float]]) -> None:
        if self.error is not None:
            return
        try:
            lg = self._logger(run_id)
            for step, points in groupby(sorted(rows, key=lambda r: r[0]), key=lambda r: r[0]):
                for _, name, value in points:
                    lg.record(name, float(value))
                lg.dump(step=int(step))
        except OSError as exc:  # a full disk: the view stops, training and its record go on
            self.error = f"{exc.filename or self.directory}: {exc.strerror}"

    def close(self) -> None:
        for lg in self._loggers.values():
            lg.close()
        self._loggers.clear()
