"""File IO: every file the package writes goes through :func:`atomic_write`, and every
``torch.save`` file it reads through :func:`load_torch_file`.

Argument checks live in :mod:`torchrl_extoken.validation`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_json", "load_torch_file"]


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Calls ``write(tmp_path)``, flushes it to disk, then renames ``tmp_path`` to ``path``.

    A crash or an exception mid-write leaves any previous file at ``path`` intact, and
    never a half-written one. The temporary file is fsync'ed before the rename and the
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
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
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

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No {what} file at {str(path)!r}.")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types on garbage input
        raise ValueError(
            f"{str(path)!r} is not a readable {what} file (corrupt or truncated?): "
            f"{type(err).__name__}: {err}"
        ) from err


def _fsync(path: str | os.PathLike, flags: int = 0) -> None:
    # fsync on any descriptor of a file flushes its data, whoever wrote it
    fd = os.open(path, os.O_RDONLY | flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
