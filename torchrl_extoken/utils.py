"""File IO: every file the package writes goes through :func:`atomic_write`, every
``torch.save`` file it reads through :func:`load_torch_file`, and the JSON records it
reads back through :func:`read_json_file`.

Argument checks live in :mod:`torchrl_extoken.validation`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_json", "load_torch_file", "read_json_file"]


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Calls ``write(tmp_path)``, flushes it to disk, then renames ``tmp_path`` to ``path``.

    A crash, an exception or a signal mid-write leaves any previous file at ``path``
    intact, and never a half-written one: on an exception, ``SIGINT`` or ``SIGTERM`` the
    temporary file is removed (a ``SIGTERM`` is then delivered again, so the process still
    dies of it); only a ``SIGKILL`` can leave it, under its temporary name
    (``.<name>.*.tmp``). An ``OSError`` (e.g. a full disk) is raised again naming ``path``. The temporary file is fsync'ed before the rename and the
    folder after it, so a power loss right after the call cannot leave an empty or
    truncated file under the final name either.

    Args:
        path: final destination.
        write: a function that writes the complete file at the path it is given.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "x.txt")
        >>> _ = atomic_write(p, lambda tmp: open(tmp, "w").write("hi"))
        >>> open(p).read()
        'hi'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    # mkstemp makes the file private (0600); give it the permissions open() would
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with _cleanup_on_sigterm():
            write(tmp)
            _fsync(tmp)
            os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, _Terminated):
            # the temporary file is gone: now die of the signal, as the process would have
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
        if isinstance(err, OSError) and err.errno is not None:
            # a full disk (ENOSPC) or a lost mount: say which file, and that nothing changed
            raise type(err)(err.errno, f"{err.strerror}: writing {str(path)!r} failed; the "
                            "file there, if any, was left as it was") from err
        raise
    # the rename lives in the folder's entries: flush them too (not possible on Windows)
    if hasattr(os, "O_DIRECTORY"):
        _fsync(path.parent, os.O_DIRECTORY)
    return path


def atomic_write_json(path: str | os.PathLike, obj) -> Path:
    """Writes ``obj`` as indented JSON to ``path`` atomically.

    Args:
        path: destination.
        obj: a JSON-serialisable object.

    Example:
        >>> import tempfile, os
        >>> p = atomic_write_json(os.path.join(tempfile.mkdtemp(), "r.json"), {"a": 1})
        >>> p.read_text().strip().startswith("{")
        True
    """

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=False, default=float)
            f.write("\n")

    return atomic_write(path, write)


def load_torch_file(path: str | os.PathLike, what: str):
    """Reads a ``torch.save`` file with ``weights_only=True`` (no pickled code runs), on CPU.

    Args:
        path: the file.
        what (str): what the file should be, for the messages (e.g. ``"TokenBook"``).

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        ValueError: if the file cannot be read (corrupt, truncated, not a torch file).

    Example:
        >>> import tempfile, os, torch
        >>> p = os.path.join(tempfile.mkdtemp(), "x.pt")
        >>> _ = atomic_write(p, lambda tmp: torch.save({"a": 1}, tmp))
        >>> load_torch_file(p, "test")
        {'a': 1}
    """
    import torch

    path = _existing_file(path, what)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types on garbage input
        raise ValueError(
            f"{str(path)!r} is not a readable {what} file (corrupt or truncated?): "
            f"{type(err).__name__}: {err}"
        ) from err


def read_json_file(path: str | os.PathLike, what: str, *, expect: type | None = dict):
    """Reads a JSON file; every way it can be unreadable raises a ``ValueError`` naming it.

    Args:
        path: the file.
        what (str): what the file should be, for the messages (e.g. ``"cell record"``).

    Keyword Args:
        expect (type, optional): the type the top-level value must have. Defaults to
            ``dict`` (a JSON object); ``None``: any.

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        ValueError: for bytes that are not UTF-8 (random bytes), text that is not JSON
            (truncated, empty), or a value of another type than ``expect``.

    Example:
        >>> import tempfile, os
        >>> p = atomic_write_json(os.path.join(tempfile.mkdtemp(), "r.json"), {"a": 1})
        >>> read_json_file(p, "record")
        {'a': 1}
    """
    path = _existing_file(path, what)
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise ValueError(f"{str(path)!r} is not a readable {what}: its bytes are not UTF-8 "
                         f"text ({err.reason} at byte {err.start}).") from err
    except ValueError as err:
        raise ValueError(f"{str(path)!r} is not a readable {what}: not JSON (truncated or "
                         f"corrupt?): {err}.") from err
    if expect is not None and not isinstance(value, expect):
        raise ValueError(f"{str(path)!r} is not a readable {what}: expected a JSON "
                         f"{'object' if expect is dict else expect.__name__}, got "
                         f"{type(value).__name__}.")
    return value


def _existing_file(path: str | os.PathLike, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No {what} file at {str(path)!r}.")
    return path


class _Terminated(BaseException):
    """A SIGTERM met inside :func:`atomic_write`: unwinds it so its temporary file goes."""


@contextlib.contextmanager
def _cleanup_on_sigterm():
    """Turns a SIGTERM into :class:`_Terminated` while the block runs, where the process
    would otherwise die at once (the default action, in the main thread)."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def terminated(signum, frame):
        raise _Terminated(signum)

    signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    finally:
        if signal.getsignal(signal.SIGTERM) is terminated:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _fsync(path: str | os.PathLike, flags: int = 0) -> None:
    # fsync on any descriptor of a file flushes its data, whoever wrote it
    fd = os.open(path, os.O_RDONLY | flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
