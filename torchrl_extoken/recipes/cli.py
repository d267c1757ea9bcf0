"""The examples' command line: one ``--flag`` per field of an ``Args`` dataclass."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap

__all__ = ["parse_args_into"]


def parse_args_into(cls, argv=None, *, description: str | None = None,
                    progress_flag: bool = False):
    """Parses the command line into ``cls``, a dataclass whose fields all have defaults.

    Each field ``some_name`` becomes ``--some-name``, typed by its default (``True`` /
    ``False`` read ``1``, ``true``, ``yes`` or ``0``, ``false``, ``no``); the docstring
    under a field is its help text.

    Args:
        cls: the ``Args`` dataclass.
        argv (list of str, optional): the arguments (default: ``sys.argv[1:]``).

    Keyword Args:
        description (str, optional): the ``--help`` header.
        progress_flag (bool): also take ``--no-progress`` (plain progress lines instead of
            bars, what a log file gets anyway), and return ``(args, progress)`` with
            ``progress`` ``True`` or ``"lines"``. Defaults to ``False``: ``args`` only.

    Returns:
        a ``cls`` instance, or ``(args, progress)`` with ``progress_flag``.

    Raises:
        TypeError: for a ``cls`` that is not a dataclass, or a field without a default.

    Example:
        >>> @dataclasses.dataclass
        ... class Args:
        ...     steps: int = 10
        ...     suite: str = "spatial"
        >>> parse_args_into(Args, ["--steps", "3"])
        Args(steps=3, suite='spatial')
        >>> parse_args_into(Args, ["--no-progress"], progress_flag=True)[1]
        'lines'
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"parse_args_into needs a dataclass, got {cls!r}.")
    helps = _field_docs(cls)
    parser = argparse.ArgumentParser(description=description)
    for field in dataclasses.fields(cls):
        if field.default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{field.name} has no default: every command-line "
                            "field needs one.")
        parser.add_argument("--" + field.name.replace("_", "-"), type=_parser_of(field.default),
                            default=field.default, help=helps.get(field.name))
    if progress_flag:
        parser.add_argument("--no-progress", dest="progress", action="store_const",
                            const="lines", default=True, help="plain progress lines instead "
                            "of bars (what a log file gets anyway)")
    values = vars(parser.parse_args(argv))
    progress = values.pop("progress", None)
    args = cls(**values)
    return (args, progress) if progress_flag else args


def _parser_of(default):
    if isinstance(default, bool):
        return _boolean
    return str if default is None else type(default)


def _boolean(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes"):
        return True
    if value in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false (1/0, yes/no), got {text!r}")


def _field_docs(cls) -> dict:
    """``{field: the docstring under it}``, read from the class's source (none without one)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and \
                isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and \
                isinstance(after.value.value, str):
            docs[node.target.id] = " ".join(after.value.value.split()).replace("%", "%%")
    return docs
