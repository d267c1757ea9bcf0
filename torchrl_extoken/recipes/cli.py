"""The command line of the examples and benchmarks: one ``--flag`` per field of a dataclass.

A field's flag parses its value by the field's type annotation (``int | None`` reads an
integer, or ``none``), not by its default's type: a field whose default is ``None`` still
reads the numbers it takes.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from collections.abc import Callable, Iterable

__all__ = ["parse_args_into", "add_field_arguments", "field_parser"]

#: how a value of each scalar type is read from the command line
_SCALARS = {int: int, float: float, str: str}
_NONE_WORDS = ("none", "None", "null")


def parse_args_into(cls, argv=None, *, description: str | None = None,
                    progress_flag: bool = False):
    """Parses the command line into ``cls``, a dataclass whose fields all have defaults.

    Each field ``some_name`` becomes ``--some-name``, read by the field's type annotation
    (:func:`field_parser`: ``True`` / ``False`` read ``1``, ``true``, ``yes`` or ``0``,
    ``false``, ``no``; an optional field also reads ``none``); the docstring under a
    field is its help text.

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
        TypeError: for a ``cls`` that is not a dataclass, a field without a default, or a
            field of a type the command line cannot give.

    Example:
        >>> @dataclasses.dataclass
        ... class Args:
        ...     steps: int = 10
        ...     suite: str = "spatial"
        ...     groups: int | None = None
        >>> parse_args_into(Args, ["--steps", "3", "--groups", "16"])
        Args(steps=3, suite='spatial', groups=16)
        >>> parse_args_into(Args, ["--no-progress"], progress_flag=True)[1]
        'lines'
    """
    parser = argparse.ArgumentParser(description=description)
    add_field_arguments(parser, cls)
    if progress_flag:
        parser.add_argument("--no-progress", dest="progress", action="store_const",
                            const="lines", default=True, help="plain progress lines instead "
                            "of bars (what a log file gets anyway)")
    values = vars(parser.parse_args(argv))
    progress = values.pop("progress", None)
    args = cls(**values)
    return (args, progress) if progress_flag else args


def add_field_arguments(parser: argparse.ArgumentParser, cls, *, skip: Iterable[str] = (),
                        defaults: bool = True) -> list[str]:
    """Adds ``--some-name`` to ``parser`` for each field ``some_name`` of the dataclass ``cls``.

    Args:
        parser (argparse.ArgumentParser): the parser.
        cls: a dataclass.

    Keyword Args:
        skip (iterable of str): fields left off the command line.
        defaults (bool): ``True`` (default): a flag not given takes the field's default
            (every field then needs one). ``False``: a flag not given is absent from the
            parsed namespace, so the caller sees only what the user set (overrides of a
            config built elsewhere).

    Returns:
        the names of the fields added.

    Raises:
        TypeError: for a ``cls`` that is not a dataclass, a field without a default (with
            ``defaults``), or a field of a type the command line cannot give (skip it).

    Example:
        >>> @dataclasses.dataclass
        ... class Config:
        ...     steps: int = 40
        ...     candidates: int | None = None
        >>> parser = argparse.ArgumentParser()
        >>> add_field_arguments(parser, Config, defaults=False)
        ['steps', 'candidates']
        >>> vars(parser.parse_args(["--candidates", "16"]))
        {'candidates': 16}
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"add_field_arguments needs a dataclass, got {cls!r}.")
    skip = set(skip)
    helps = _field_docs(cls)
    added = []
    for field in dataclasses.fields(cls):
        if field.name in skip or not field.init:
            continue
        has_default = field.default is not dataclasses.MISSING
        if defaults and not has_default:
            raise TypeError(f"{cls.__name__}.{field.name} has no default: every command-line "
                            "field needs one.")
        parser.add_argument("--" + field.name.replace("_", "-"), dest=field.name,
                            type=field_parser(cls, field.name),
                            default=field.default if defaults else argparse.SUPPRESS,
                            help=helps.get(field.name))
        added.append(field.name)
    return added


def field_parser(cls, name: str) -> Callable[[str], object]:
    """The function that reads field ``name`` of the dataclass ``cls`` from one argument.

    The field's type annotation decides: ``bool`` reads ``1/0``, ``true/false``,
    ``yes/no``; ``int``, ``float`` and ``str`` read their type; ``X | None`` reads ``X``
    or ``none``; ``bool | str`` reads a boolean word as the bool, any other text as
    itself; ``tuple[float, ...]`` and ``list[int]`` read comma-separated items. In a
    union with a type the command line cannot give (``str | GRPOEnvSpec``), the
    readable part is read. Without a usable annotation, the default's type decides.

    Args:
        cls: a dataclass.
        name (str): one of its fields.

    Raises:
        TypeError: for a field of a type the command line cannot give (a nested config,
            a tuple of tuples).

    Example:
        >>> @dataclasses.dataclass
        ... class Config:
        ...     bounds: tuple[float, float] | None = (0.1, 0.9)
        >>> field_parser(Config, "bounds")("0.2,0.8"), field_parser(Config, "bounds")("none")
        ((0.2, 0.8), None)
    """
    field = {f.name: f for f in dataclasses.fields(cls)}[name]
    try:
        hint = typing.get_type_hints(cls)[name]
    except Exception:  # noqa: BLE001  an annotation naming what this module cannot see
        hint = None
    if hint is None:
        default = field.default
        if default is dataclasses.MISSING or default is None:
            raise TypeError(f"{cls.__name__}.{name}: its annotation {field.type!r} cannot be "
                            "resolved, and no default tells its type.")
        hint = type(default)
    parser = _parser_of(hint)
    if parser is None:
        raise TypeError(f"{cls.__name__}.{name} is a {hint} field, which the command line "
                        "cannot give: leave it off (skip=) or give it a simpler type.")
    return parser


def _parser_of(hint):
    """The reader of one argument of type ``hint``, or ``None`` for a type it cannot read."""
    if hint is bool:
        return _boolean
    if hint in _SCALARS:
        return _wrap(_SCALARS[hint])
    origin, parts = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        optional = type(None) in parts
        kinds = [p for p in parts if p is not type(None)]
        readable = [p for p in kinds if _parser_of(p) is not None]
        if not readable:
            return None
        if bool in readable and str in readable:
            read = _bool_or_text
        elif len(readable) == 1:
            read = _parser_of(readable[0])
        else:  # the first readable type that takes the text
            read = _first_of([_parser_of(p) for p in readable])
        return _optional(read) if optional else read
    if origin in (tuple, list) and parts:
        items = [p for p in parts if p is not Ellipsis]
        if len(set(items)) != 1 or items[0] not in _SCALARS:
            return None
        return _sequence(_SCALARS[items[0]], origin,
                         None if Ellipsis in parts or origin is list else len(parts))
    return None


def _named(parse, name: str):
    # argparse names a reader in its message: "invalid <name> value: 'x'"
    parse.__name__ = name
    return parse


def _wrap(read):
    return _named(lambda text: read(text), read.__name__)


def _optional(read):
    def parse(text: str):
        return None if text.strip() in _NONE_WORDS else read(text)
    return _named(parse, f"{read.__name__} (or none)")


def _first_of(readers):
    def parse(text: str):
        for read in readers:
            try:
                return read(text)
            except (ValueError, argparse.ArgumentTypeError):
                continue
        raise ValueError(text)
    return _named(parse, " or ".join(r.__name__ for r in readers))


def _sequence(read, kind, length: int | None):
    def parse(text: str):
        items = [read(item.strip()) for item in text.split(",") if item.strip()]
        if length is not None and len(items) != length:
            raise argparse.ArgumentTypeError(f"expected {length} comma-separated "
                                             f"{read.__name__} values, got {text!r}")
        return kind(items)
    return _named(parse, f"comma-separated {read.__name__}")


def _bool_or_text(text: str):
    try:
        return _boolean(text)
    except argparse.ArgumentTypeError:
        return text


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
