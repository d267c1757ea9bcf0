"""Progress that reads well at a terminal and in a log file.

Every long loop of the package (warm-up SFT, GRPO steps, evaluation, demos, benchmark
cells) reports through :func:`progress_bar`. At a terminal it is a tqdm bar. Where the
stream is not a terminal (a log file, CI, ``nohup``), tqdm would still write every frame,
joined by carriage returns: a 3,000-step warm-up bar became thousands of frames on one
"line". There it is a plain line at the start, then at most one line per ~10% of the
total or per 30 s, whichever comes first, and a last line at the end.

The ``progress`` argument of the package's functions takes:

* ``True``: a bar at a terminal, plain lines elsewhere (the default);
* ``"lines"``: plain lines always (what a ``--no-progress`` flag asks for);
* ``False``: nothing.
"""

from __future__ import annotations

import sys
import time

from tqdm.auto import tqdm

__all__ = ["progress_bar", "LineProgress", "PROGRESS_CHOICES", "check_progress"]

#: what a ``progress`` argument may be
PROGRESS_CHOICES = (True, False, "lines")


def check_progress(progress) -> bool | str:
    """Validates a ``progress`` argument (``True``, ``False`` or ``"lines"``).

    Example:
        >>> check_progress("lines")
        'lines'
    """
    if progress is True or progress is False or progress == "lines":
        return progress
    raise ValueError(f"progress must be True (a bar at a terminal, lines elsewhere), "
                     f"'lines' or False, got {progress!r}.")


class LineProgress(tqdm):
    """A tqdm whose output is whole lines: the first, one per ``every`` of the total or
    per ``seconds``, and the last.

    Keyword Args:
        every (float): the fraction of ``total`` between lines. Defaults to ``0.1``.
        seconds (float): the longest gap between lines. Defaults to ``30``.
        **kwargs: forwarded to ``tqdm`` (``total``, ``desc``, ``initial``, ``unit``...).

    Example:
        >>> import io
        >>> out = io.StringIO()
        >>> for _ in LineProgress(range(100), desc="demo", file=out):
        ...     pass
        >>> lines = out.getvalue().splitlines()
        >>> len(lines), "\\r" in out.getvalue(), lines[-1].startswith("demo: 100%")
        (11, False, True)
    """

    def __init__(self, *args, every: float = 0.1, seconds: float = 30.0, **kwargs):
        self._every, self._seconds = float(every), float(seconds)
        self._line_n, self._line_t = None, 0.0
        kwargs.setdefault("mininterval", 0.0)
        kwargs.setdefault("miniters", 1)
        kwargs.setdefault("dynamic_ncols", False)
        kwargs.setdefault("ncols", 100)
        super().__init__(*args, **kwargs)

    def display(self, msg=None, pos=None):
        if msg == "":  # tqdm clearing its line: a log has no line to clear
            return False
        n, total, now = self.n, self.total, time.monotonic()
        first = self._line_n is None
        due = first or (n != self._line_n and (
            now - self._line_t >= self._seconds
            or (total and n - self._line_n >= self._every * total)
            or (total is not None and n >= total)))
        if due:
            self._write_line()
        return True

    def _write_line(self) -> None:
        self.fp.write(self.__str__() + "\n")
        self.fp.flush()
        self._line_n, self._line_t = self.n, time.monotonic()

    def close(self):
        if not self.disable and self._line_n is not None and self._line_n != self.n:
            self._write_line()  # the last line: where the loop ended
        self.leave = False  # the line is written; tqdm would add a newline or a "\r"
        super().close()


def progress_bar(iterable=None, *, progress=True, stream=None, **kwargs) -> tqdm:
    """A progress reporter for a loop: a tqdm bar, plain log lines, or nothing.

    Args:
        iterable (optional): what to iterate over (as for ``tqdm``).

    Keyword Args:
        progress (bool or str): ``True`` (a bar where ``stream`` is a terminal, lines
            elsewhere), ``"lines"`` or ``False`` (silent). Defaults to ``True``.
        stream (file, optional): where it writes. Defaults to ``sys.stderr``.
        **kwargs: forwarded to ``tqdm`` (``total``, ``desc``, ``initial``, ``unit``...).

    Returns:
        a ``tqdm`` (so ``update``, ``set_postfix``, ``close`` and iteration all work).

    Example:
        >>> bar = progress_bar(range(3), progress=False, desc="quiet")
        >>> list(bar)
        [0, 1, 2]
    """
    progress = check_progress(progress)
    stream = sys.stderr if stream is None else stream
    if progress is False:
        return tqdm(iterable, disable=True, **kwargs)
    is_tty = getattr(stream, "isatty", lambda: False)()
    if progress is True and is_tty:
        return tqdm(iterable, file=stream, **kwargs)
    return LineProgress(iterable, file=stream, **kwargs)
