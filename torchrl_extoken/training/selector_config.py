"""The token selector's section of a run's config (:class:`SelectorConfig`).

A :class:`~torchrl_extoken.training.GRPOConfig` holds it as ``config.selector``; its
fields are recorded (and may be given) under their *record names*, ``selector_<field>``
(``selector_lr`` for ``selector.lr``), the names presets and run records use.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

from .config_fields import SELECTOR_FIELDS, check_fields

__all__ = ["SelectorConfig", "SELECTOR_PREFIX", "selector_record_names"]

#: the prefix of the selector section's record names (``selector_lr`` for ``lr``)
SELECTOR_PREFIX = "selector_"
SELECTOR_BASELINES = ("task", "state")


@dataclass
class SelectorConfig:
    """How the token selector learns by REINFORCE (``GRPOConfig(tokens="selector")``).

    The defaults are the ExToken paper's: one update every 5 RL steps, one Adam step at
    lr 3e-3, sampling at temperature 2, the per-task running-mean baseline.

    Example:
        >>> SelectorConfig(lr=3e-4, epochs=5).validate().epochs
        5
        >>> SelectorConfig(baseline="group").validate()
        Traceback (most recent call last):
        ...
        ValueError: selector_baseline must be one of ['task', 'state'], got 'group'.
    """

    every: int = 5
    """RL steps between selector updates (on the records since the last)"""
    lr: float = 3e-3
    """the learning rate of the selector's own Adam (the policy's ``GRPOConfig.lr`` plays no
    part)"""
    epochs: int = 1
    """gradient steps of each update on its records (the baseline moves once, on the first)"""
    temperature: float = 2.0
    """sampling temperature of the selector during RL"""
    entropy_coef: float = 0.0
    """entropy bonus of the selector's REINFORCE loss"""
    baseline_decay: float = 0.9
    """decay of the per-task running-mean reward baseline"""
    baseline: str = "task"
    """"task" (a running per-task mean) or "state" (the mean of the same initial state's
    rollouts, leave-one-out; needs GRPOConfig.token_assignment="per_rollout")"""
    epsilon: float = 0.0
    """epsilon-uniform mixture of the selector's sampling (and of its log-prob in
    REINFORCE): every token keeps at least epsilon / K"""

    def validate(self) -> SelectorConfig:
        """Raises a ``ValueError`` naming the first bad setting (by its record name);
        returns ``self``."""
        if self.baseline not in SELECTOR_BASELINES:
            raise ValueError(f"selector_baseline must be one of {list(SELECTOR_BASELINES)}, got "
                             f"{self.baseline!r}.")
        rates = (self.lr, self.temperature)
        if all(isinstance(v, numbers.Real) for v in rates) and not (self.lr > 0 and self.temperature > 0):
            raise ValueError(f"selector_lr and selector_temperature must be > 0, got "
                             f"{self.lr} and {self.temperature}.")
        check_fields(self, SELECTOR_FIELDS, prefix=SELECTOR_PREFIX)
        return self


def selector_record_names() -> dict:
    """``{record name: SelectorConfig field}``, e.g. ``"selector_lr": "lr"``.

    Example:
        >>> selector_record_names()["selector_every"]
        'every'
    """
    return {SELECTOR_PREFIX + f.name: f.name for f in dataclasses.fields(SelectorConfig)}
