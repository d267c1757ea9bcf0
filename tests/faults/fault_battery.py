"""The fault battery's shared parts: a case, the one check of what the user gets, the tally.

The argument kinds (:class:`Count`, :class:`Real`, :class:`Pair`, :class:`Flag`,
:class:`Choice`, :class:`Text`, :class:`Tasks`) and :func:`cases_of` derive a field's or
argument's bad values from its type and documented range.

A :class:`Fault` is a bad input and what it must give: an error of a type whose message
names the argument, the value and what is allowed, or a documented fallback's warning
that names them. :func:`expect_fault` is the only assertion the battery makes. It sorts
each case's outcome into one of :data:`OUTCOMES` before it asserts, and :data:`TALLY`
counts them per surface: tests/faults/conftest.py prints the table at the end of a run,
and ``scripts/fault_battery_count.py`` prints it for docs/RELIABILITY.md.
"""

from __future__ import annotations

import dataclasses
import signal
import threading
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field

#: what a case can give: the two a case may (``clear``, ``warned``) and the four it may not
OUTCOMES = ("clear", "warned", "silent", "unclear", "hung")
#: {surface: Counter(cases=, clear=, warned=, silent=, unclear=, hung=)}
TALLY: dict[str, Counter] = defaultdict(Counter)
#: seconds a case may take before it counts as hung
HANG_SECONDS = 120


@dataclass(frozen=True)
class Fault:
    """One bad input.

    Attributes:
        id (str): the case's name in the test ids.
        value: the bad value (what the entry point or config field receives).
        names (tuple of str): what the message must contain: the argument, the value as
            it prints, and a fragment of what is allowed.
        error (type, tuple of types, or None): the exception type; ``None`` for a warning.
        warning (type): the warning category when ``error`` is ``None``.
    """

    id: str
    value: object
    names: tuple[str, ...]
    error: type | tuple[type, ...] | None = ValueError
    warning: type = UserWarning
    extra: dict = field(default_factory=dict)


class _Hung(BaseException):
    """Raised into a case that ran past :data:`HANG_SECONDS`."""


def _call_with_deadline(call, seconds: int):
    if threading.current_thread() is not threading.main_thread():
        return call()

    def expire(signum, frame):
        raise _Hung()

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        return call()
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def outcome_of(case: Fault, call) -> tuple[str, str]:
    """Runs ``call()`` and sorts what it gives for ``case`` into one of :data:`OUTCOMES`.

    Returns ``(outcome, what it gave)``: ``clear`` (the error type, naming every one of
    ``case.names``), ``warned`` (a warning of the category naming them, where ``case``
    documents a fallback), ``silent`` (nothing raised, nothing warned), ``unclear`` (an
    error or warning of another type, or one whose message misses a name), or ``hung``
    (no answer in :data:`HANG_SECONDS`).
    """
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        try:
            _call_with_deadline(call, HANG_SECONDS)
            error = None
        except _Hung:
            return "hung", f"no answer in {HANG_SECONDS} s"
        except Exception as err:  # noqa: BLE001  every error is sorted, not raised
            error = err
    warned = [str(w.message) for w in record if issubclass(w.category, case.warning)]
    if error is not None:
        message = f"{type(error).__name__}: {error}"
        if case.error is None or not isinstance(error, case.error):
            return "unclear", f"{message} (expected {_names_of(case)})"
        missing = [n for n in case.names if n not in str(error)]
        if missing:
            return "unclear", f"the {type(error).__name__} does not name {missing}: {message}"
        return "clear", message
    if case.error is not None or not warned:
        others = [f"{w.category.__name__}: {w.message}" for w in record]
        return "silent", f"accepted{'; warned ' + str(others) if others else ''}"
    message = " | ".join(warned)
    missing = [n for n in case.names if n not in message]
    if missing:
        return "unclear", f"the warning does not name {missing}: {message!r}"
    return "warned", message


def _names_of(case: Fault) -> str:
    if case.error is None:
        return f"a {case.warning.__name__}"
    kinds = case.error if isinstance(case.error, tuple) else (case.error,)
    return " or ".join(k.__name__ for k in kinds)


def expect_fault(surface: str, case: Fault, call) -> None:
    """Calls ``call()``, tallies its outcome under ``surface``, and asserts that it gives
    what ``case`` says (:func:`outcome_of`)."""
    outcome, detail = outcome_of(case, call)
    TALLY[surface]["cases"] += 1
    TALLY[surface][outcome] += 1
    assert outcome in ("clear", "warned"), f"{case.id}: {outcome}: {detail}"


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




def tally_table(tally: dict[str, Counter] | None = None, *, markdown: bool = False) -> list[str]:
    """The tally as lines: one per surface, then the total (none for an empty tally)."""
    tally = TALLY if tally is None else tally
    if not tally:
        return []
    columns = ("cases", *OUTCOMES)
    rows = [(surface, [tally[surface][c] for c in columns]) for surface in sorted(tally)]
    rows.append(("total", [sum(r[1][i] for r in rows) for i in range(len(columns))]))
    if markdown:
        return ["| surface | " + " | ".join(columns) + " |",
                "|---|" + "---:|" * len(columns),
                *(f"| {name} | " + " | ".join(map(str, counts)) + " |" for name, counts in rows)]
    width = max(len(name) for name, _ in rows) + 2
    return [f"{'surface':<{width}}" + "".join(f"{c:>9}" for c in columns),
            *(f"{name:<{width}}" + "".join(f"{n:>9}" for n in counts) for name, counts in rows)]


def comparable_history(history) -> list[dict]:
    """A run's logged history without its timings: what a rerun must repeat exactly."""
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in history]


def weights_hash(module) -> str:
    """SHA-256 of a module's state dict, names and bytes: equal only for equal weights."""
    import hashlib

    import torch

    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
