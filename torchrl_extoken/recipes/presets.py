"""The recipe's presets: the settings a run starts from, and the trainer's modes.

A run's config stacks up in three layers, lowest first: :class:`GRPOConfig`'s field
defaults, a preset (:data:`RECIPE_GRPO`, :data:`RECIPE_SELECTOR`, a mode's
:data:`MODE_SETTINGS`), and the user's overrides.
"""

from __future__ import annotations

__all__ = ["MODES", "MODE_SETTINGS", "RECIPE_GRPO", "RECIPE_GRPO_V1", "RECIPE_SELECTOR",
           "RECIPE_K", "RECIPE_WARMUP_STEPS", "RECIPE_START", "FEW_SHOT_START"]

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
