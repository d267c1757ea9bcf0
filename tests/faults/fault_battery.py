"""The fault battery's shared parts: a case, the one check of what the user gets, the tally.

A :class:`Fault` is a bad input and what it must give: an error of a type whose message
names the argument, the value and what is allowed, or a documented fallback's warning
that names them. :func:`expect_fault` is the only assertion the battery makes;
:data:`TALLY` counts the outcomes per surface, printed at the end of the run.
"""

from __future__ import annotations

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
