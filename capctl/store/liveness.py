"""Who is alive: the host and process names capctl records, the one rule for when a running run or
job is dead (:func:`dead_reason`), and marking dead processes' runs stale. :mod:`capctl.store.repo`
re-exports these names."""

from __future__ import annotations

import os
import socket
from datetime import timedelta

from sqlalchemy import select, update

from capctl.store.db import Store, utcnow
from capctl.store.models import Run

__all__ = ["STALE_AFTER_S", "this_host", "process_name", "parse_process", "dead_reason", "mark_stale_runs",
           "mark_process_runs_stale", "end_own_runs"]

STALE_AFTER_S = 120.0


def this_host() -> str:
    """The host name capctl records for runs and workers: ``$CAPCTL_HOST``, else the machine's."""
    return os.environ.get("CAPCTL_HOST") or socket.gethostname()


def process_name(pid: int | None = None) -> str:
    """``host:pid``: what names a worker (unique while it lives, on every machine)."""
    return f"{this_host()}:{os.getpid() if pid is None else pid}"


def parse_process(name: str | None) -> tuple[str, int] | None:
    """``(host, pid)`` of a :func:`process_name`; None for any other name (older workers' ``w0``)."""
    if not name:
        return None
    host, sep, pid = name.rpartition(":")
    if not sep or not host or not pid.isdigit():
        return None
    return host, int(pid)


def dead_reason(host: str | None, pid: int | None, beat, stale_after_s: float, now=None) -> str | None:
    """The one rule for when a running job or run is dead, or None while it may be alive.

    Dead: its heartbeat is older than ``stale_after_s`` (killed with -9, machine lost, on any host),
    or at once when it ran on this host and its process no longer exists (a zombie counts as gone).
    """
    now = now or utcnow()
    if beat is None or beat < now - timedelta(seconds=stale_after_s):
        return f"no heartbeat for more than {stale_after_s:g} s (process died?)"
    if host == this_host() and pid is not None and pid != os.getpid() and not _pid_alive(pid):
        return f"process {pid} on {host} is gone (killed?)"
    return None


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this host exists and is not a zombie (dead, not yet reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        pass
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):  # no /proc: trust kill(pid, 0)
        return True


def mark_stale_runs(store: Store, stale_after_s: float = STALE_AFTER_S) -> list[int]:
    """Runs marked running that are not (:func:`dead_reason`): mark them stale.

    A read-only database is left as it is (nothing is marked; the runs show as recorded).
    """
    if store.read_only:
        return []
    now = utcnow()
    with store.session() as s:
        running = list(s.execute(select(Run.id, Run.heartbeat_at, Run.host, Run.pid).where(Run.status == "running")))
        stale = {}
        for rid, beat, rhost, pid in running:
            why = dead_reason(rhost, pid, beat, stale_after_s, now)
            if why:
                stale[rid] = why
        for rid, why in stale.items():
            s.execute(update(Run).where(Run.id == rid, Run.status == "running").values(status="stale", error=why))
        return sorted(stale)


def mark_process_runs_stale(store: Store, host: str, pid: int, why: str) -> list[int]:
    """The running runs of a process taken for dead (its job was handed back): stale, so that the
    job's next attempt resumes them instead of starting another run of their config, and released:
    the row names no process (``pid`` cleared; ``why`` names the worker), so that if the process was
    only paused, its next own heartbeat finds the run no longer its own and it stops
    (:class:`~capctl.errors.RunTakenOver`) instead of training beside the next attempt."""
    with store.session() as s:
        ids = list(s.scalars(select(Run.id).where(Run.status == "running", Run.host == host, Run.pid == pid)))
        if ids:
            s.execute(update(Run).where(Run.id.in_(ids), Run.status == "running").values(
                status="stale", error=why, pid=None))
        return ids


def end_own_runs(store: Store, status: str, error: str) -> list[int]:
    """Runs this process opened that are still running (a failure while one was being set up, before
    its recorder took over): give them ``status`` and the error, so none is left running."""
    with store.session() as s:
        ids = list(s.scalars(select(Run.id).where(Run.status == "running", Run.host == this_host(),
                                                  Run.pid == os.getpid())))
        if ids:
            s.execute(update(Run).where(Run.id.in_(ids), Run.status == "running").values(
                status=status, error=error, ended_at=utcnow()))
        return ids
