"""A watchdog on collector worker processes: a dead worker ends the run with an error naming it.

TorchRL's multi-process collectors check their workers only inside some waits. A worker
killed at another moment (during the policy-weight sync, a reset, the collector's own
shutdown) can leave the main process blocked on a pipe that will never answer: a
``SIGKILL``-ed MultiSync worker of a running ``train_grpo`` left it hanging for minutes.
And where TorchRL does notice, its check can fail on its own cleanup ("Cannot close a
process while it is still running") and hide which worker died.

:class:`WorkerWatchdog` polls the workers' liveness from a thread. When one has died it
records which (index, pid, exit code), kills the others, and delivers a signal to the
main thread, whose handler raises :class:`WorkerDiedError` from wherever the main thread
was blocked. ``train_grpo`` runs its collection under one, so a dead worker stops the run
within about a second; the last checkpoint then resumes it exactly.

A worker that is alive but never answers (stopped, deadlocked, a lost node) is the other
hang: :meth:`WorkerWatchdog.deadline` bounds a wait, and a wait that outlasts it raises
:class:`CollectionTimeoutError` naming what it waited for, the same way.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence

__all__ = ["WorkerWatchdog", "WorkerDiedError", "CollectionTimeoutError", "COLLECT_TIMEOUT_S"]

#: how long an EOF or a broken pipe waits for the dead worker to show as dead
_REAP_GRACE_S = 2.0
#: the longest one step's collection may wait for its workers (far above any step's
#: collection on this project's scales: a stalled worker, not a slow one, reaches it)
COLLECT_TIMEOUT_S = 3600.0


class WorkerDiedError(RuntimeError):
    """A collector worker process died; ``worker`` is its index, ``pid`` and ``exitcode`` its ids."""

    def __init__(self, message: str, *, worker: int, pid: int | None, exitcode: int | None):
        super().__init__(message)
        self.worker, self.pid, self.exitcode = worker, pid, exitcode


class CollectionTimeoutError(TimeoutError):
    """A wait on the collection's workers outlasted its deadline; ``what`` is what it
    waited for and ``seconds`` the deadline.

    Example:
        >>> raise CollectionTimeoutError("waited 5 s for step 3's collection", what="x",
        ...                              seconds=5.0)
        Traceback (most recent call last):
        ...
        torchrl_extoken.training.watchdog.CollectionTimeoutError: waited 5 s for step 3's collection
    """

    def __init__(self, message: str, *, what: str, seconds: float):
        super().__init__(message)
        self.what, self.seconds = what, seconds


def _describe(exitcode: int | None) -> str:
    if exitcode is None:
        return "no exit code"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


class WorkerWatchdog:
    """Raises :class:`WorkerDiedError` in the main thread as soon as a worker process dies.

    Use it as a context manager around the code that talks to the workers. Outside the
    main thread (where no signal handler can be installed) it still records the death
    and raises on :meth:`check` and at exit.

    Args:
        processes (callable or sequence): the workers, ``multiprocessing.Process``-like
            (``is_alive()``, ``pid``, ``exitcode``), or a callable returning them (read at
            every poll, for collectors that start their workers lazily).

    Keyword Args:
        what (str): how the error names the workers. Defaults to ``"collector worker"``.
        hint (str): appended to the error (e.g. how to resume). Defaults to ``""``.
        interval (float): seconds between polls. Defaults to ``0.5``.
        signum (int): the signal delivered to the main thread. Defaults to ``SIGUSR1``.

    Example:
        >>> import multiprocessing as mp, time
        >>> p = mp.get_context("spawn").Process(target=time.sleep, args=(30,))
        >>> p.start()
        >>> try:
        ...     with WorkerWatchdog([p], interval=0.1):
        ...         p.kill()
        ...         time.sleep(10)
        ... except WorkerDiedError as err:
        ...     print(err.worker, "SIGKILL" in str(err))
        0 True
    """

    def __init__(
        self,
        processes: Callable[[], Sequence] | Sequence,
        *,
        what: str = "collector worker",
        hint: str = "",
        interval: float = 0.5,
        signum: int = signal.SIGUSR1,
    ):
        if not interval > 0:
            raise ValueError(f"interval must be > 0 seconds, got {interval!r}.")
        self._processes = processes if callable(processes) else (lambda: processes)
        self.what, self.hint, self.interval, self.signum = what, hint, float(interval), signum
        self.error: WorkerDiedError | CollectionTimeoutError | None = None
        self._waiting: tuple[str, float, float] | None = None  # (what, seconds, until)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._previous = None
        self._armed = False

    def _dead(self) -> WorkerDiedError | None:
        dead = []
        for i, p in enumerate(self._processes() or ()):
            if getattr(p, "_closed", False):
                continue
            try:
                alive = p.is_alive()
            except ValueError:  # closed meanwhile
                continue
            if not alive:
                dead.append((i, p.pid, p.exitcode))
        if not dead:
            return None
        # when one worker dies, the collector may stop the others with SIGTERM before this
        # poll: the worker that died of something else is the cause, and is named first
        dead.sort(key=lambda d: d[2] == -signal.SIGTERM)
        i, pid, exitcode = dead[0]
        msg = f"{self.what} {i} (pid {pid}) died, {_describe(exitcode)}; the run stopped."
        if len(dead) > 1:
            msg += " Also stopped: " + ", ".join(
                f"{self.what} {j} (pid {q}, {_describe(c)})" for j, q, c in dead[1:]) + "."
        if self.hint:
            msg += " " + self.hint
        return WorkerDiedError(msg, worker=i, pid=pid, exitcode=exitcode)

    def _kill_others(self) -> None:
        # the survivors would otherwise wait on the dead one (or we on them) at shutdown
        for p in self._processes() or ():
            try:
                if not getattr(p, "_closed", False) and p.is_alive():
                    p.kill()
            except (ValueError, OSError):
                pass

    def _overdue(self) -> CollectionTimeoutError | None:
        waiting = self._waiting
        if waiting is None or time.monotonic() < waiting[2]:
            return None
        what, seconds, _ = waiting
        msg = (f"Waited {seconds:g} s for {what}, and no {self.what} answered; the run "
               "stopped (the workers were killed).")
        if self.hint:
            msg += " " + self.hint
        return CollectionTimeoutError(msg, what=what, seconds=seconds)

    @contextlib.contextmanager
    def deadline(self, what: str, seconds: float | None):
        """Bounds the wait inside the block: past ``seconds`` the workers are killed and
        :class:`CollectionTimeoutError` naming ``what`` is raised in the main thread.

        Args:
            what (str): what the block waits for (the message names it).
            seconds (float or None): the deadline (``None``: none).

        Example:
            >>> with WorkerWatchdog([]) as dog, dog.deadline("step 1's collection", 60):
            ...     pass
        """
        if seconds is not None and not seconds > 0:
            raise ValueError(f"deadline seconds must be > 0 or None, got {seconds!r}.")
        self._waiting = None if seconds is None else (what, float(seconds),
                                                      time.monotonic() + float(seconds))
        try:
            yield self
        finally:
            self._waiting = None
        self.check()

    def _watch(self) -> None:
        while not self._stop.wait(self.interval):
            error = self._dead() or self._overdue()
            if error is not None:
                self.error = error
                self._kill_others()
                if self._armed:
                    os.kill(os.getpid(), self.signum)
                return

    def _on_signal(self, signum, frame):
        if self.error is not None:
            raise self.error
        if callable(self._previous):
            self._previous(signum, frame)

    def check(self) -> None:
        """Raises the recorded :class:`WorkerDiedError` (or :class:`CollectionTimeoutError`),
        if a worker has died (or a wait outlasted its deadline)."""
        if self.error is not None:
            raise self.error

    def __enter__(self) -> WorkerWatchdog:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(self.signum, self._on_signal)
            self._armed = True
        self._thread = threading.Thread(target=self._watch, name="worker-watchdog", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._armed:
            signal.signal(self.signum, self._previous if self._previous is not None
                          else signal.SIG_DFL)
            self._armed = False
        if exc_type is not None and self.error is None:
            # the main thread may have met the death first (e.g. TorchRL's own check, or
            # an EOF on the worker's pipe): a SIGKILL-ed worker closes its pipes a moment
            # before it is reaped, so give is_alive() a little while to see it
            deadline = time.monotonic() + _REAP_GRACE_S
            self.error = self._dead()
            while self.error is None and time.monotonic() < deadline and \
                    issubclass(exc_type, (EOFError, OSError)):
                time.sleep(0.05)
                self.error = self._dead()
        if self.error is not None and not isinstance(exc, WorkerDiedError |
                                                     CollectionTimeoutError):
            # whatever the dead worker made the main thread raise, name the worker
            raise self.error from exc
        return False
