"""The local pool: ``n`` worker processes on this machine (``capctl worker``), waited for and reaped,
the jobs of any that died handed back."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Sequence

from capctl.queue.claiming import requeue_stale
from capctl.store import repo
from capctl.store.db import Store


def start_workers(argv: Sequence[str], n: int, capture_stderr: bool = False) -> list[subprocess.Popen]:
    """``n`` processes of the worker command line ``argv``; ``capture_stderr``: their stderr as text
    pipes (``p.stderr``), for a caller that prints their lines itself."""
    return [subprocess.Popen(list(argv), stderr=subprocess.PIPE if capture_stderr else None,
                             text=capture_stderr or None) for _ in range(n)]


def wait_workers(procs: Sequence[subprocess.Popen], on_tick: Callable[[], None] | None = None,
                 poll_s: float = 0.5) -> None:
    """Until every worker has exited (each is reaped as it ends, so a dead one is never taken for
    alive), ``on_tick()`` every ``poll_s``. Ctrl-C, or SIGTERM of this process (``kill`` of
    ``capctl run``, a batch system's stop: unwound as Ctrl-C by ``sigterm_as_interrupt``), stops
    them all with SIGTERM, so that each hands its job back, waits for them, and re-raises. Until
    session 14 a SIGTERM of the pool alone ended it and left its workers training, orphaned."""
    from capctl.pipeline import sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():
            while [p for p in procs if p.poll() is None]:  # poll() every one: it reaps those that ended
                if on_tick is not None:
                    on_tick()
                time.sleep(poll_s)
    except KeyboardInterrupt:
        for p in procs:
            p.terminate()  # SIGTERM: each worker hands its job back
        for p in procs:
            p.wait()
        raise


def reap_workers(store: Store, procs: Sequence[subprocess.Popen], stale_after_s: float
                 ) -> tuple[list[str], list[int]]:
    """After :func:`wait_workers`: why each worker that did not exit cleanly died, and the jobs of dead
    workers handed back to the queue."""
    died = []
    for p in procs:
        if p.returncode != 0:
            how = f"signal {-p.returncode}" if p.returncode < 0 else f"exit code {p.returncode}"
            died.append(f"worker {repo.process_name(p.pid)} died ({how})")
    return died, requeue_stale(store, stale_after_s)
