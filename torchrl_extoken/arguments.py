"""Argument rules: an argument's type and range as one value, checked by one call.

A rule is ``rule(name, value)``: it returns nothing, or raises a ``ValueError`` that
names the argument, the value and what is allowed. Entry points check their arguments
with a table of rules (:func:`check_arguments`) before any work starts; the run configs
check their fields with theirs (:func:`check_fields`,
:mod:`torchrl_extoken.training.config_fields`). The rules are built from the checks of
:mod:`torchrl_extoken.validation`:

* :func:`count` an integer budget (floats refused: they reach ``range`` and tensor shapes);
* :func:`number` a finite real inside bounds;
* :func:`flag`, :func:`choice`, :func:`text`, :func:`path_like`;
* :func:`task_list` task ids or names;
* :func:`optional` and :func:`pair` wrap another rule.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

from .validation import check_bool, check_int, check_real

__all__ = ["Rule", "count", "number", "flag", "choice", "text", "path_like", "optional",
           "pair", "task_list", "check_fields", "check_arguments"]

#: ``rule(name, value)`` raises a ``ValueError`` naming ``name``, ``value`` and what is allowed
Rule = Callable[[str, object], None]


def count(low: int | None = 1) -> Rule:
    """An integer ``>= low`` (``None``: any integer); floats, even ``8.0``, are refused.

    Example:
        >>> count(1)("steps", 2.5)
        Traceback (most recent call last):
        ...
        ValueError: steps must be an integer >= 1, got 2.5 (a float).
    """
    return lambda name, value: check_int(name, value, low, strict=True)


def number(low: float | None = None, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False) -> Rule:
    """A finite real inside the bounds (see :func:`~torchrl_extoken.validation.check_real`).

    Example:
        >>> number(0, low_open=True)("lr", float("inf"))
        Traceback (most recent call last):
        ...
        ValueError: lr must be > 0, got inf (not finite).
    """
    return lambda name, value: check_real(name, value, low, high, low_open=low_open,
                                          high_open=high_open)


def flag() -> Rule:
    """``True`` or ``False``.

    Example:
        >>> flag()("resume", 1)
        Traceback (most recent call last):
        ...
        ValueError: resume must be True or False, got 1.
    """
    return check_bool


def choice(*options) -> Rule:
    """One of ``options``.

    Example:
        >>> choice("csv", "tensorboard")("logger", "wandb")
        Traceback (most recent call last):
        ...
        ValueError: logger must be one of ['csv', 'tensorboard'], got 'wandb'.
    """
    def rule(name, value):
        # an unhashable or odd value compares unequal to every option: still named
        if not any(value is option or (isinstance(value, type(option)) and value == option)
                   for option in options):
            raise ValueError(f"{name} must be one of {list(options)}, got {value!r}.")
    return rule


def text(nonempty: bool = True) -> Rule:
    """A string (not empty unless ``nonempty=False``).

    Example:
        >>> text()("ray_address", "")
        Traceback (most recent call last):
        ...
        ValueError: ray_address must be a non-empty string, got ''.
    """
    def rule(name, value):
        if not isinstance(value, str) or (nonempty and not value):
            raise ValueError(f"{name} must be a non-empty string, got {value!r}.")
    return rule


def path_like() -> Rule:
    """A non-empty ``str`` or ``os.PathLike`` (a folder or file to write).

    Example:
        >>> path_like()("out", 3)
        Traceback (most recent call last):
        ...
        ValueError: out must be a path (a non-empty str or os.PathLike), got 3.
    """
    def rule(name, value):
        if not isinstance(value, str | os.PathLike) or not os.fspath(value):
            raise ValueError(f"{name} must be a path (a non-empty str or os.PathLike), got "
                             f"{value!r}.")
    return rule


def optional(rule: Rule) -> Rule:
    """``None``, or what ``rule`` accepts.

    Example:
        >>> optional(count(1))("train_init_states", None) is None
        True
    """
    def check(name, value):
        if value is not None:
            rule(name, value)
    return check


def pair(rule: Rule, *, increasing: bool = False) -> Rule:
    """A ``(low, high)`` pair whose items ``rule`` accepts (``increasing``: ``low < high``).

    Example:
        >>> pair(number(0, 1), increasing=True)("keep_return_bounds", (0.9, 0.1))
        Traceback (most recent call last):
        ...
        ValueError: keep_return_bounds must be a pair (low, high) with low < high, got (0.9, 0.1).
    """
    def check(name, value):
        if not isinstance(value, tuple | list) or len(value) != 2:
            raise ValueError(f"{name} must be a pair (low, high), got {value!r}.")
        for i, item in enumerate(value):
            rule(f"{name}[{i}]", item)
        if increasing and not value[0] < value[1]:
            raise ValueError(f"{name} must be a pair (low, high) with low < high, got "
                             f"{value!r}.")
    return check


def task_list() -> Rule:
    """A list (or tuple) of task ids (integers ``>= 0``) or task names; the env spec checks
    that each exists.

    Example:
        >>> task_list()("tasks", [0, 1.5])
        Traceback (most recent call last):
        ...
        ValueError: tasks[1] must be an integer >= 0, got 1.5 (a float).
    """
    def rule(name, value):
        if not isinstance(value, list | tuple):
            raise ValueError(f"{name} must be a list of task ids or names, got {value!r}.")
        for i, task in enumerate(value):
            if not isinstance(task, str):
                check_int(f"{name}[{i}]", task, 0, strict=True)
    return rule


def check_fields(config, rules: Mapping[str, Rule], *, prefix: str = "") -> None:
    """Runs ``rules[name](prefix + name, value)`` on each field of ``config`` the table names.

    Args:
        config: a config dataclass.
        rules (mapping): ``{field name: rule}``.

    Keyword Args:
        prefix (str): prepended to the names in messages (a section's record names,
            ``"selector_"``).

    Example:
        >>> from torchrl_extoken.training import GRPOConfig
        >>> check_fields(GRPOConfig(checkpoint_every=0), {"checkpoint_every": count(1)})
        Traceback (most recent call last):
        ...
        ValueError: checkpoint_every must be an integer >= 1, got 0.
    """
    for name, rule in rules.items():
        rule(prefix + name, getattr(config, name))


def check_arguments(rules: Mapping[str, Rule], **values) -> None:
    """Runs ``rules[name](name, value)`` on each argument given.

    Example:
        >>> check_arguments({"steps": count(0)}, steps=-1)
        Traceback (most recent call last):
        ...
        ValueError: steps must be an integer >= 0, got -1.
    """
    for name, value in values.items():
        rules[name](name, value)
