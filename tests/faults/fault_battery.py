"""The fault battery's shared parts: a case, the one check of what the user gets, the tally.

The argument kinds (:class:`Count`, :class:`Real`, :class:`Pair`, :class:`Flag`,
:class:`Choice`, :class:`Text`, :class:`Tasks`) and :func:`cases_of` derive a field's or
argument's bad values from its type and documented range.

A :class:`Fault` is a bad input and what it must give: an error of a type whose message
names the argument, the value and what is allowed, or a documented fallback's warning
that names them. :func:`expect_fault` is the only assertion the battery makes;
:data:`TALLY` counts the outcomes per surface, printed at the end of the run.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import pytest

#: {surface: Counter(cases=, clear=, warned=)}, printed by tests/faults/conftest.py
TALLY: dict[str, Counter] = defaultdict(Counter)


@dataclass(frozen=True)
class Fault:
    """One bad input.

    Attributes:
        id (str): the case's name in the test ids.
        value: the bad value (what the entry point or config field receives).
        names (tuple of str): what the message must contain: the argument, the value as
            it prints, and a fragment of what is allowed.
        error (type or None): the exception type; ``None`` for a warning.
        warning (type): the warning category when ``error`` is ``None``.
    """

    id: str
    value: object
    names: tuple[str, ...]
    error: type | None = ValueError
    warning: type = UserWarning
    extra: dict = field(default_factory=dict)


def expect_fault(surface: str, case: Fault, call) -> None:
    """Calls ``call()`` and asserts that it gives what ``case`` says, then tallies it."""
    TALLY[surface]["cases"] += 1
    if case.error is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pytest.raises(case.error) as info:
                call()
        message = str(info.value)
        kind = "clear"
    else:
        with pytest.warns(case.warning) as record:
            call()
        message = " | ".join(str(w.message) for w in record if issubclass(w.category,
                                                                            case.warning))
        kind = "warned"
    missing = [n for n in case.names if n not in message]
    assert not missing, (f"{case.id}: the {type(info.value).__name__ if case.error else 'warning'}"
                         f" does not name {missing}: {message!r}")
    TALLY[surface][kind] += 1


NAN, INF = float("nan"), float("inf")


@dataclasses.dataclass(frozen=True)
class Count:
    """An integer >= low (None: any integer)."""

    low: int | None = 1
    optional: bool = False
    #: an integral float (8.0) is documented to pass, as the int
    integral_ok: bool = False


@dataclasses.dataclass(frozen=True)
class Real:
    """A finite real in the documented interval."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    optional: bool = False


@dataclasses.dataclass(frozen=True)
class Pair:
    """A (low, high) pair of reals >= low (increasing: low < high)."""

    low: float = 0.0
    high: float | None = None
    increasing: bool = False
    optional: bool = False


@dataclasses.dataclass(frozen=True)
class Flag:
    """True or False."""


@dataclasses.dataclass(frozen=True)
class Choice:
    """One of the options."""

    options: tuple
    optional: bool = False
    #: a value that is not a string raises this (the suite: a name or a GRPOEnvSpec)
    type_error: type = ValueError


@dataclasses.dataclass(frozen=True)
class Text:
    """A non-empty string (optional: or None)."""

    optional: bool = True


@dataclasses.dataclass(frozen=True)
class Tasks:
    """A list of task ids in [0, num_tasks) or names."""

    num_tasks: int


def _allowed_count(kind: Count) -> str:
    return "an integer" if kind.low is None else f"an integer >= {kind.low}"


def _interval(kind: Real) -> str:
    g = "{:g}".format
    if kind.low is not None and kind.high is not None:
        return (f"in {'(' if kind.low_open else '['}{g(kind.low)}, {g(kind.high)}"
                f"{')' if kind.high_open else ']'}")
    if kind.low is not None:
        return f"{'>' if kind.low_open else '>='} {g(kind.low)}"
    return "a finite number"


def cases_of(name: str, kind) -> list[Fault]:
    """The bad values of one field, derived from its kind and documented range."""
    def fault(tag, value, *names):
        return Fault(f"{name}-{tag}", value, (name, *names))

    out = []
    if isinstance(kind, Count):
        allowed = _allowed_count(kind)
        low = 0 if kind.low is None else kind.low
        out += [fault("str", str(low + 1), repr(str(low + 1)), allowed),
                fault("float", low + 0.5, repr(low + 0.5), allowed),
                *([] if kind.integral_ok else
                  [fault("integral-float", float(low + 7), repr(float(low + 7)), allowed)]),
                fault("bool", True, "True", allowed),
                fault("nan", NAN, "nan", allowed), fault("inf", INF, "inf", allowed),
                fault("list", [low + 1], repr([low + 1]), allowed)]
        if kind.low is not None:
            out.append(fault("below", kind.low - 1, f"got {kind.low - 1}", allowed))
            out.append(fault("far-below", kind.low - 100, f"got {kind.low - 100}", allowed))
        if not kind.optional:
            out.append(fault("none", None, "None", allowed))
    elif isinstance(kind, Real):
        allowed = _interval(kind)
        out += [fault("str", "0.5", "'0.5'", allowed), fault("bool", True, "True", allowed),
                fault("nan", NAN, "nan", allowed), fault("inf", INF, "inf", allowed),
                fault("-inf", -INF, "-inf", allowed), fault("list", [0.5], "[0.5]", allowed),
                fault("complex", 1j, "1j", allowed)]
        if kind.low is not None:
            below = kind.low if kind.low_open else kind.low - 0.5
            out.append(fault("below", below, f"got {below!r}", allowed))
        if kind.high is not None:
            above = kind.high if kind.high_open else kind.high + 0.5
            out.append(fault("above", above, f"got {above!r}", allowed))
        if not kind.optional:
            out.append(fault("none", None, "None", allowed))
    elif isinstance(kind, Pair):
        out += [fault("one", (0.5,), "(0.5,)", "pair"),
                fault("three", (0.1, 0.2, 0.3), "(0.1, 0.2, 0.3)", "pair"),
                fault("str", "ab", "'ab'", "pair"), fault("scalar", 0.5, "0.5", "pair"),
                fault("nan", (NAN, 0.5), "nan", f"{name}[0]"),
                fault("inf", (0.1, INF), "inf", f"{name}[1]"),
                fault("below", (kind.low - 1.0, 0.5), f"{kind.low - 1.0!r}", f"{name}[0]")]
        if kind.high is not None:
            out.append(fault("above", (0.1, kind.high + 1.0), f"{kind.high + 1.0!r}",
                             f"{name}[1]"))
        if kind.increasing:
            out.append(fault("reversed", (0.9, 0.1), "(0.9, 0.1)", "low < high"))
        if not kind.optional:
            out.append(fault("none", None, "None", "pair"))
    elif isinstance(kind, Flag):
        out += [fault("str", "no", "'no'", "True or False"),
                fault("int", 1, "got 1", "True or False"),
                fault("none", None, "None", "True or False"),
                fault("list", [True], "[True]", "True or False")]
    elif isinstance(kind, Choice):
        first = repr(next(o for o in kind.options if o is not None))
        wrong = [fault("int", 3, "3", first), fault("list", ["x"], "['x']", first)]
        if not kind.optional:
            wrong.append(fault("none", None, "None", first))
        if kind.type_error is not ValueError:
            wrong = [dataclasses.replace(c, error=kind.type_error) for c in wrong]
        out += [fault("unknown", "nope", "'nope'", first), fault("empty", "", "''", first),
                *wrong]
    elif isinstance(kind, Text):
        out += [fault("empty", "", "''", "string"), fault("int", 3, "got 3", "string")]
    elif isinstance(kind, Tasks):
        out += [fault("float-id", [0.5], "0.5", "integer"),
                fault("negative-id", [-1], "-1", "integer >= 0"),
                fault("out-of-range", [kind.num_tasks], str(kind.num_tasks),
                      f"< {kind.num_tasks}"),
                fault("unknown-name", ["no_such_task"], "'no_such_task'", "expected one of"),
                fault("str", "0", "'0'", "list of task ids"),
                fault("nested", [[0]], "[0]", "integer"),
                fault("nan", [NAN], "nan", "integer"),
                fault("empty", [], "tasks is empty", "task ids")]
    return out


