"""Process lookups the worker-fault tests share (a helper module, not a test module)."""

from __future__ import annotations

import os
import signal
from pathlib import Path


def _parent(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:  # the process ended while we looked
        return None
    # "pid (comm) state ppid ...": comm may hold spaces and parentheses
    return int(stat.rsplit(")", 1)[1].split()[1])


def descends_from(pid: int, ancestor: int) -> bool:
    """Whether ``pid`` is ``ancestor``'s child, grandchild, ... (by ``/proc/<pid>/stat``).

    Example:
        >>> descends_from(os.getpid(), os.getppid())
        True
    """
    seen = set()
    while pid not in (None, 0, 1) and pid not in seen:
        seen.add(pid)
        pid = _parent(pid)
        if pid == ancestor:
            return True
    return False


def ray_collector_pids() -> list[int]:
    """The pids of *this process's* Ray collector workers (title ``ray::Collector...``).

    Ray renames a worker process after the actor class it hosts, so ``/proc/<pid>/cmdline``
    is how a test finds one to kill without going through our own collector's bookkeeping.
    Only the descendants of this process count: under ``pytest -n 2`` another test worker
    may run a Ray cluster of its own at the same time, and its collectors are not ours to
    kill (a test that killed one saw its own run finish unharmed).

    Example:
        >>> all(isinstance(pid, int) for pid in ray_collector_pids())
        True
    """
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:  # the process ended while we looked
                continue
            if cmd.startswith(b"ray::Collector") and descends_from(int(entry.name),
                                                                   os.getpid()):
                pids.append(int(entry.name))
    return pids


def kill_if_alive(pid: int | None) -> None:
    """SIGKILLs ``pid`` if it is still there: a test's cleanup after a worker fault.

    Example:
        >>> kill_if_alive(None)  # nothing to clean up
    """
    if pid is None:
        return
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:  # already gone, as the test intended
        pass
