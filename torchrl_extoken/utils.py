"""Small shared helpers: atomic file writes, argument checks."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_json", "check_one_of", "num_tokens_of"]


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Calls ``write(tmp_path)`` then renames ``tmp_path`` to ``path``.

    A crash or an exception mid-write leaves any previous file at ``path`` intact, and
    never a half-written one.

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
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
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


def check_one_of(what: str, value, choices) -> None:
    """Raises a ``ValueError`` naming ``value`` unless it is one of ``choices``.

    Args:
        what: what the value is, for the message (e.g. ``"split"``).
        value: the value given.
        choices: the accepted values.

    Example:
        >>> check_one_of("split", "test", ("train", "eval"))
        Traceback (most recent call last):
        ...
        ValueError: Unknown split 'test'; expected one of ('train', 'eval').
    """
    if value not in choices:
        raise ValueError(f"Unknown {what} {value!r}; expected one of {tuple(choices)}.")


def num_tokens_of(source) -> int:
    """The number of exploration tokens ``K`` that ``source`` declares.

    Accepts an ``int``, or any object with an integer ``K`` or ``num_tokens`` attribute
    (a :class:`~torchrl_extoken.tokens.TokenBook`, an :class:`ExTokenPolicyNet`, an
    :class:`ExTokenActor`, an exploration-token transform, ...).

    Args:
        source: an ``int`` or an object exposing ``num_tokens`` / ``K``.

    Example:
        >>> num_tokens_of(4)
        4
    """
    if isinstance(source, bool):
        raise TypeError(f"Expected a number of tokens, got the bool {source!r}.")
    if isinstance(source, int):
        return source
    # a TokenBook's K is an attribute (its num_tokens(task) is a per-task method)
    for attr in ("K", "num_tokens"):
        value = getattr(source, attr, None)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    raise TypeError(
        f"Cannot read a number of exploration tokens from {type(source).__name__}: expected "
        "an int or an object with an integer 'K' or 'num_tokens' attribute."
    )
