"""What every stage shares: a run's outcome, its row (:func:`start_run`) and directory, the recorder
of its curve and status, and its recorded config read back as specs."""

from __future__ import annotations

import shutil
import signal
import sys
import time
import traceback
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capctl.errors import RunTakenOver, TrainingElsewhere, UserError
from capctl.evaluation.batch import EvaluationResult
from capctl.provenance import git_commit, package_versions
from capctl.store import repo
from capctl.store.db import Store
from capctl.store.queries import CLOCK_PEERS, CLOCK_TRAIN, CLOCK_UNIX, train_seconds

Progress = Callable[[int, int], None]


@dataclass
class TrainOutcome:
    run_id: int
    status: str  # "finished" | "already-finished"
    timesteps: int
    steps_per_s: float | None = None
    selected: dict[str, Any] | None = None  # model_selection: the model artifact's meta


@dataclass
class EvalOutcome:
    run_id: int
    result: EvaluationResult | None
    reused: bool
    per_state: list[dict[str, Any]]
    trace_path: Path | None
    label: str  # what was evaluated: ``run7``, ``run7at300000`` (``step``) or the controller's name


class Terminated(KeyboardInterrupt):
    """SIGTERM, unwinding as Ctrl-C does (every ``except KeyboardInterrupt`` catches it).

    A subclass, not KeyboardInterrupt itself: CPython marks a KeyboardInterrupt "unhandled" when it
    passes through code evaluated from C (``PyRun_String``, as native extensions' ``exec`` do) and
    then ends the process by SIGINT (exit -2) even after Python code caught it, which it does only
    for the exact type. A worker stopped by SIGTERM must exit with its own code (130)."""


@contextmanager
def sigterm_as_interrupt():
    """Let ``kill`` (SIGTERM) unwind like Ctrl-C, so the run is marked interrupted on the way out."""
    def handler(signum, frame):
        raise Terminated(f"signal {signum}")

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not in the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def start_run(store: Store, e, *, name: str, kind: str, config: dict[str, Any],
              provenance: tuple[dict[str, str], str | None] | None = None, **columns: Any) -> int:
    """The id of a new run row of experiment ``e`` (a ``capctl.config`` experiment; its row is made or
    refreshed first) with ``config`` as its identity, the package versions and git commit it runs
    with, and ``columns`` (seed, algo, reward, profile, total_timesteps, parent_run_id). Every stage
    opens its runs here.

    A training (an expert or a learner) is refused while a live run of the same kind and config is
    running (another process training it: two runs of one identity would race for its checkpoints
    and rows). The caller marks dead runs stale once (:func:`capctl.store.repo.mark_stale_runs`),
    before it decides whether to resume one, and this check reads the same statuses: were they marked
    again here, a process that died between the two would leave its run stale and this call would
    start a second run beside it instead of the resume the queue asks for; it is refused instead,
    and the queue's next claim resumes it.

    ``provenance``: ``(versions, git commit)`` to record in place of this process's, for a run whose
    result another run's code made (:func:`capctl.pipeline.learners.select_trained_learner`)."""
    if kind in ("expert", "learner"):
        live = repo.find_run(store, repo.config_hash(config), kind, ["running"])
        if live is not None:
            raise TrainingElsewhere(f"run {live.id} ({live.name}) of this config is already training, in process "
                                    f"{live.pid} on {live.host}: one config trains in one run; wait for it to finish, "
                                    "or stop it and resume it", live.id)
    exp_id = repo.ensure_experiment(store, e.key, e.id, e.variant, e.description, e.perturbations)
    versions, commit = provenance if provenance is not None else (package_versions(), git_commit())
    return repo.create_run(store, name=name, kind=kind, experiment_id=exp_id, config=config,
                           versions=versions, git_commit=commit, **columns)


def stored_identity(store: Store, config: dict[str, Any], kind: str) -> tuple[str, int | None]:
    """``(config hash, id of its finished run or None)``: the identity a run of ``config`` has, and
    the stored run a call of it would find and return (the queue adds such a job as done)."""
    h = repo.config_hash(config)
    done = repo.find_run(store, h, kind, ["finished"])
    return h, done.id if done is not None else None


def run_dir(store: Store, run_id: int, name: str) -> Path:
    d = store.results_dir / "runs" / f"{run_id:05d}-{name}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def warn(msg: str) -> None:
    """A note for the user on stderr (the pipeline's only output of its own)."""
    print(f"capctl: {msg}", file=sys.stderr)


def _drop_artifacts_after(store: Store, run_id: int, kind: str, step: int) -> None:
    """Remove a run's ``kind`` artifacts (rows and files) recorded after ``step`` (a resume's start)."""
    _remove_artifacts(store, [a for a in repo.artifacts_of(store, run_id, kind)
                              if a.step is not None and int(a.step) > step])


def _remove_artifacts(store: Store, arts) -> None:
    """Delete these artifacts' files (or folders) under the results directory, and their rows."""
    for a in arts:
        p = store.results_dir / a.path
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        repo.remove_artifact(store, a.id)


class RunRecorder:
    """Buffered learning-curve writes, heartbeats, the clock of a training (``trains``: an expert's
    or a learner's, :meth:`clock`), and the run's status on the way out."""

    def __init__(self, store: Store, run_id: int, *, trains: bool = True) -> None:
        self.store, self.run_id, self.trains = store, run_id, trains
        self._buf: list[tuple[int, str, float]] = []
        self._clock: tuple[float, float | None] | None = None  # (monotonic start, train_s at the start)
        self._clocked: int | None = None  # the step last clocked
        self._peers = 1  # the runs this process trains together (recording's)

    def clock(self, step: int) -> None:
        """Record the training's clock (:data:`CLOCK_UNIX`, :data:`CLOCK_TRAIN`, :data:`CLOCK_PEERS`)
        at ``step``, once per step; a no-op outside :meth:`recording` (whose entry starts the clock)."""
        if self._clock is None or step == self._clocked:
            return
        t0, base = self._clock
        vals = {CLOCK_UNIX: time.time()}
        if base is not None:
            vals[CLOCK_TRAIN] = base + time.monotonic() - t0
        vals[CLOCK_PEERS] = float(self._peers)
        self.metrics(step, vals)
        self._clocked = step

    def metrics(self, step: int, vals: dict[str, float]) -> None:
        self._buf.extend((step, k, v) for k, v in vals.items())
        if len(self._buf) > 200:
            self.flush()

    def flush(self) -> None:
        repo.add_metrics(self.store, self.run_id, self._buf)
        self._buf.clear()

    def heartbeat(self, step: int | None = None) -> None:
        """The run's heartbeat and steps done; :class:`~capctl.errors.RunTakenOver` when another
        process has resumed the run since (this one was paused past its stale-after, or cut off
        from the database, and its job went to another worker): this process must write no more."""
        if not repo.heartbeat(self.store, self.run_id, step, own=True):
            try:
                run = repo.get_run(self.store, self.run_id)
                holder = (f"{run.host}:{run.pid}, {run.status}" if run.pid is not None
                          else f"released, {run.status}: {run.error}")
            except UserError:  # get_run's answer for a run that is not in the database
                holder = "the run is gone"
            raise RunTakenOver(f"run {self.run_id} is held by another process now ({holder}), so "
                               f"{repo.process_name()} stops training it and writes nothing more to it")

    def replace_artifact(self, kind: str, path: Path, save: Callable[[Path], None], step: int) -> None:
        """Write a new artifact of this kind and drop the older ones (the big replay buffers)."""
        _remove_artifacts(self.store, repo.artifacts_of(self.store, self.run_id, kind))
        save(path)
        repo.add_artifact(self.store, self.run_id, kind, path, step=step)

    @contextmanager
    def recording(self, steps_done: Callable[[], int], peers: int = 1):
        """Run the body; mark the run finished, interrupted (Ctrl-C, SIGTERM) or failed. The
        training clock starts here, from the seconds recorded at the step it resumes from; ``peers``:
        the runs this process trains together with this one included (a lockstep group's size)."""
        self._peers = peers
        if self.trains:  # an expert or a learner (an evaluation has its started_at and ended_at)
            kept = train_seconds(self.store, self.run_id)  # a resume cut the clock back to its step
            # a run resumed from a checkpoint of before the clock has no training seconds to go on from
            base = kept if kept is not None else (0.0 if steps_done() == 0 else None)
            self._clock = (time.monotonic(), base)
        try:
            with sigterm_as_interrupt():
                yield self
        except RunTakenOver:
            raise  # the run is another process's now: its curve and status are that one's to write
        except KeyboardInterrupt:
            _safe_flush(self.flush)
            repo.end_run(self.store, self.run_id, "interrupted", "interrupted (Ctrl-C or SIGTERM)", steps_done(),
                         own=True)
            raise
        except BaseException as exc:
            _safe_flush(self.flush)
            repo.end_run(self.store, self.run_id, "failed", "".join(traceback.format_exception_only(exc)).strip(),
                         steps_done(), own=True)
            raise
        self.heartbeat()  # refuses (RunTakenOver) before anything is written if another process holds the run
        self.clock(steps_done())
        self.flush()
        repo.finish_run(self.store, self.run_id, steps_done(), own=True)


def _safe_flush(flush: Callable[[], None]) -> None:
    try:
        flush()
    except Exception:  # the database may be what failed; the run row still gets its status
        pass
