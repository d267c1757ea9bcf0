"""Per-field checks of the run configs: each field's type and range, as one table per config.

A config's ``validate`` runs its table first (:func:`check_fields`), so a value of the
wrong type or range is named before any check that combines fields reads it. The rules
are built from the shared helpers of :mod:`torchrl_extoken.validation`:

* :func:`count` an integer budget (floats refused: they reach ``range`` and tensor shapes);
* :func:`number` a finite real inside bounds;
* :func:`flag`, :func:`choice`, :func:`text`, :func:`path_like`;
* :func:`task_list` task ids or names;
* :func:`optional` and :func:`pair` wrap another rule.

:data:`GRPO_FIELDS`, :data:`SELECTOR_FIELDS` and :data:`RECAP_FIELDS` are the tables of
:class:`~torchrl_extoken.training.GRPOConfig`, its selector section and
:class:`~torchrl_extoken.training.RecapConfig`'s own fields.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

from ..validation import check_bool, check_int, check_one_of, check_real

__all__ = ["Rule", "count", "number", "flag", "choice", "text", "path_like", "optional",
           "pair", "task_list", "check_fields", "GRPO_FIELDS", "SELECTOR_FIELDS",
           "RECAP_FIELDS"]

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
        ValueError: Unknown logger 'wandb'; expected one of ('csv', 'tensorboard').
    """
    def rule(name, value):
        # an unhashable or odd value compares unequal to every option: still named
        check_one_of(name, value, options)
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


_POSITIVE = number(0, low_open=True)
_UNIT = number(0, 1, low_open=True)  # (0, 1]: a discount or GAE's lambda

#: the per-field rules of :class:`~torchrl_extoken.training.GRPOConfig`; the choice fields
#: (``sampling``, ``collector``, ...) and the fields that combine (``token_mask``) are
#: checked by ``validate`` itself
GRPO_FIELDS: dict[str, Rule] = {
    "tasks": optional(task_list()), "train_init_states": optional(count(1)),
    "group_size": count(2), "rollouts_per_step": count(1),
    "candidates_per_group": optional(count(1)),
    "rollout_filter": optional(choice("random", "diverse", "custom")), "steps": count(1),
    "temperature": _POSITIVE, "noise_std": _POSITIVE,
    "noise_correlation": number(0, 1, high_open=True),
    "noise_std_lr": optional(_POSITIVE),
    "noise_std_bounds": optional(pair(_POSITIVE, increasing=True)),
    "mean_offset": flag(), "lr": _POSITIVE, "anneal_lr": flag(),
    "target_kl": optional(_POSITIVE), "adaptive_lr": flag(), "epochs": count(1),
    "minibatch_size": count(1), "clip_epsilon": pair(number(0)),
    "max_grad_norm": optional(_POSITIVE), "entropy_coef": number(), "kl_coef": number(0),
    "keep_return_bounds": optional(pair(number(0, 1), increasing=True)),
    "gae_gamma": _UNIT, "gae_lambda": _UNIT, "value_lr": _POSITIVE, "skip_solved": count(0),
    "update_policy": flag(), "eval_every": count(0), "eval_init_states": count(1),
    "eval_oracle": flag(), "num_workers": count(1), "ray_address": optional(text()),
    "seed": count(None), "out": optional(path_like()), "checkpoint_every": count(1),
    "resume": flag(), "progress": choice(True, False, "lines"),
}

#: the per-field rules of :class:`~torchrl_extoken.training.SelectorConfig` (named by their
#: record names, ``selector_lr``)
SELECTOR_FIELDS: dict[str, Rule] = {
    "every": count(1), "lr": _POSITIVE, "epochs": count(1), "temperature": _POSITIVE,
    "entropy_coef": number(), "baseline_decay": number(0, 1), "epsilon": number(0, 1, high_open=True),
}

#: the per-field rules of :class:`~torchrl_extoken.training.RecapConfig`'s own fields
RECAP_FIELDS: dict[str, Rule] = {
    "sft_steps": count(0), "sft_batch_size": count(1), "lr_floor": number(0, 1, high_open=True),
    "indicator_dropout": number(0, 1, high_open=True), "sft_checkpoint_every": count(1),
    "gamma": _UNIT, "value_steps": count(0), "value_lr": _POSITIVE,
    "value_batch_size": count(1), "value_hidden": count(1),
    "advantage_threshold": optional(number()),
    "positive_fraction": number(0, 1, low_open=True, high_open=True),
}
