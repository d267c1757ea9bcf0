"""Process lookups the worker-fault tests share (a helper module, not a test module)."""

from __future__ import annotations

import os
import signal
from pathlib import Path


def ray_collector_pids() -> list[int]:
    """The pids of this machine's Ray collector workers (their title starts ``ray::Collector``).

    Ray renames a worker process after the actor class it hosts, so ``/proc/<pid>/cmdline``
    is how a test finds one to kill without going through our own collector's bookkeeping.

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
            if cmd.startswith(b"ray::Collector"):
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
