"""The recipe's presets: the settings a run starts from, and the trainer's modes.

A run's config stacks up in layers, lowest first: :class:`GRPOConfig`'s field defaults
(or a ``base`` config), the named presets (:data:`PRESETS`: :data:`RECIPE_GRPO`,
:data:`RECIPE_SELECTOR`, ...), the user's overrides, and the mode's
:data:`MODE_SETTINGS`. :func:`run_config` builds it, and records where each value came
from (``config.sources``, printed by :func:`~torchrl_extoken.training.format_config`).
"""

from __future__ import annotations

import dataclasses

from ..training import GRPOConfig
from ..training.selector_config import selector_record_names
from ..validation import check_one_of

__all__ = ["MODES", "MODE_SETTINGS", "RECIPE_GRPO", "RECIPE_GRPO_V1", "RECIPE_SELECTOR",
           "RECIPE_K", "RECIPE_WARMUP_STEPS", "RECIPE_START", "FEW_SHOT_START", "PRESETS",
           "run_config"]

#: the trainer's modes and the ``GRPOConfig.tokens`` each one sets
MODES = {"grpo": None, "uniform": "uniform", "extoken": "selector", "selector_only": "selector"}
#: every ``GRPOConfig`` field each mode sets (``selector_only``: ExToken's tokens with
#: GRPO's policy update switched off, so only the selector learns)
MODE_SETTINGS = {"grpo": {"tokens": None, "update_policy": True},
                 "uniform": {"tokens": "uniform", "update_policy": True},
                 "extoken": {"tokens": "selector", "update_policy": True},
                 "selector_only": {"tokens": "selector", "update_policy": False}}

#: tokens per task of the recipe: one per behaviour mode of the embedded suite's tasks
RECIPE_K = 3
#: SFT steps of the recipe's warm-up, token policy and baseline alike (a converged warm-up)
RECIPE_WARMUP_STEPS = 12000

#: The GRPO settings that the recorded benchmark grids ran with, fixed so that their
#: cells still resume: G = 8, Gaussian rollouts of std 0.1 around the expected bin value
#: at lr 3e-5, 4 epochs of 256-decision minibatches, greedy evaluation with the expected
#: value, one token per group, and the selector updated every 5 steps.
RECIPE_GRPO_V1 = dict(group_size=8, sampling="gaussian", noise_std=0.1, lr=3e-5, epochs=4,
                      minibatch_size=256, eval_decoding="mean", token_assignment="per_group",
                      selector_every=5)

#: The GRPO settings the recipe's benchmarks share (every mode alike); a run takes them
#: through ``run_config(mode, RECIPE_GRPO, ...)``.
RECIPE_GRPO = dict(RECIPE_GRPO_V1)

#: The token selector's training in the recipe, on top of :data:`RECIPE_GRPO`: one token
#: per *rollout*, so a group's G rollouts compare tokens at the same initial state, the
#: same-state (leave-one-out) baseline, sampling at temperature 1, an entropy bonus of
#: 0.05 in the REINFORCE loss, and 5 Adam steps at lr 3e-4 per update.
RECIPE_SELECTOR = dict(token_assignment="per_rollout", selector_baseline="state",
                       selector_temperature=1.0, selector_entropy_coef=0.05, selector_lr=3e-4,
                       selector_epochs=5)


#: a benchmark scale's start settings that make it the recipe's own RL start (every task,
#: 50 demos per task, K=3, the converged warm-up): those scales share one cache per seed
RECIPE_START = dict(tasks=None, demos_per_task=50, K=RECIPE_K, warmup_steps=RECIPE_WARMUP_STEPS)

#: The paper's few-shot RL start (ExToken's warm-up): K=3 tokens per task, the SFT on 2
#: demos per cluster only (6 per task, ``demos_used="subset"``: the demos closest to each
#: centroid), 2,000 SFT steps, expected-value decoding at evaluation. Both policies
#: (token-conditioned and baseline) train on the same 6 demos. A benchmark scale with
#: these settings starts from ``start_path(suite, seed, "fewshot")``.
FEW_SHOT_START = dict(tasks=None, demos_per_task=50, K=RECIPE_K, warmup_steps=2000,
                      demos_used="subset", per_cluster=2)

#: the presets :func:`run_config` stacks, by name
PRESETS = {"grpo": RECIPE_GRPO, "grpo_v1": RECIPE_GRPO_V1, "selector": RECIPE_SELECTOR}


def run_config(mode: str | None = None, presets=(), *, base: GRPOConfig | None = None,
               cls: type = GRPOConfig, **overrides) -> GRPOConfig:
    """A run's config: defaults (or ``base``), then ``presets``, the overrides, the mode.

    The config records where each value came from in ``config.sources`` (``{record
    name: source}``): a preset's name, ``"user"`` or ``"mode <mode>"``; a value not
    listed there is ``base``'s or its field's default.
    :func:`~torchrl_extoken.training.format_config` prints them.

    Args:
        mode (str, optional): ``"grpo"``, ``"uniform"``, ``"extoken"`` or
            ``"selector_only"``: sets ``tokens`` and ``update_policy``
            (:data:`MODE_SETTINGS`). ``None``: the config's own.
        presets (sequence): names of :data:`PRESETS` (or dicts of settings), applied
            in order.

    Keyword Args:
        base (GRPOConfig, optional): the config to start from instead of the defaults;
            its ``sources`` carry over.
        cls (type): the config class without ``base``. Defaults to :class:`GRPOConfig`
            (:class:`~torchrl_extoken.training.RecapConfig` for RECAP).
        **overrides: the user's settings, by field name (the selector section's also by
            record name, ``selector_lr=...``).

    Raises:
        ValueError: for an unknown mode or preset, or an override that contradicts the
            mode (e.g. ``tokens=None`` with mode ``extoken``).

    Example:
        >>> config = run_config("extoken", ["grpo", "selector"], steps=3)
        >>> config.tokens, config.selector.lr, config.group_size
        ('selector', 0.0003, 8)
        >>> config.sources["selector_lr"], config.sources["steps"], config.sources["tokens"]
        ('selector', 'user', 'mode extoken')
    """
    settings, sources = {}, dict(getattr(base, "sources", None) or {})
    for preset in presets:
        if isinstance(preset, str):
            check_one_of("preset", preset, tuple(PRESETS))
            name, values = preset, PRESETS[preset]
        else:
            name, values = "preset", dict(preset)
        settings.update(values)
        sources.update(dict.fromkeys(values, name))
    settings.update(overrides)
    sources.update(dict.fromkeys(_record_names(overrides), "user"))
    if mode is not None:
        check_one_of("mode", mode, tuple(MODES))
        for name, value in MODE_SETTINGS[mode].items():
            if name in overrides and overrides[name] != value:
                raise ValueError(f"{name}={overrides[name]!r} contradicts mode {mode!r}, which "
                                 f"sets {name}={value!r}: leave {name} to the mode.")
        settings.update(MODE_SETTINGS[mode])
        sources.update(dict.fromkeys(MODE_SETTINGS[mode], f"mode {mode}"))
    config = cls(**settings) if base is None else dataclasses.replace(base, **settings)
    config.sources = sources
    return config


def _record_names(settings: dict) -> list:
    """The record names ``settings`` sets (a whole ``selector`` section: all of its own)."""
    names = []
    for name in settings:
        names += list(selector_record_names()) if name == "selector" else [name]
    return names
