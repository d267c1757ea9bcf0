"""The field tables of the run configs: each field's type and range.

A config's ``validate`` runs its table first (:func:`~torchrl_extoken.arguments.check_fields`),
so a value of the wrong type or range is named before any check that combines fields
reads it. :data:`GRPO_FIELDS`, :data:`SELECTOR_FIELDS` and :data:`RECAP_FIELDS` are the
tables of :class:`~torchrl_extoken.training.GRPOConfig`, its selector section and
:class:`~torchrl_extoken.training.RecapConfig`'s own fields.
"""

from __future__ import annotations

from ..arguments import (
                         Rule,
                         check_fields,
                         choice,
                         count,
                         flag,
                         number,
                         optional,
                         pair,
                         path_like,
                         task_list,
                         text,
)

__all__ = ["GRPO_FIELDS", "SELECTOR_FIELDS", "RECAP_FIELDS", "check_fields"]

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
    "eval_oracle": flag(), "eval_oracle_every": count(0),
    "eval_num_envs": optional(count(1)), "num_workers": count(1), "ray_address": optional(text()),
    "seed": count(None), "out": optional(path_like()), "checkpoint_every": count(1),
    "resume": choice(True, False, "force"), "progress": choice(True, False, "lines"),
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
