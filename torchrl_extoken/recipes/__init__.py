"""Recipes: the factories and the reporting that examples, benchmarks and trainers share.

* :mod:`~torchrl_extoken.recipes.factories`: :func:`make_demos`, :func:`make_book`,
  :func:`make_actor`, :func:`make_env`, :func:`make_warmup`, :func:`argmax_mode_tokens`;
* :mod:`~torchrl_extoken.recipes.rl`: :func:`make_selector` (the token selector's
  warm-up) and :func:`run_mode` (one GRPO run per trainer mode, on copies);
* :mod:`~torchrl_extoken.recipes.presets`: the recipe's settings (:data:`RECIPE_GRPO`,
  :data:`RECIPE_SELECTOR`, the modes' :data:`MODE_SETTINGS`, ...);
* :mod:`~torchrl_extoken.recipes.reporting`: :func:`versions`,
  :func:`source_fingerprint`, :func:`command_line`, :func:`write_results`;
* :mod:`~torchrl_extoken.recipes.cells`: benchmark grids run cell by cell, one JSON
  record per finished cell (:class:`Grid`, :func:`run_cells`, :func:`load_cells`).

This is the top library layer: it may import every other one, and nothing in the
package imports it (see docs/ARCHITECTURE.md).
"""

from .cells import (
    SCALES,
    Cell,
    Grid,
    add_cell_arguments,
    default_out,
    load_cells,
    parse_shard,
    run_cells,
)
from .cli import parse_args_into
from .factories import (
    WORKER_GROUP_OFFSET,
    WarmupRun,
    argmax_mode_tokens,
    make_actor,
    make_book,
    make_demos,
    make_env,
    make_warmup,
)
from .presets import (
    FEW_SHOT_START,
    MODE_SETTINGS,
    MODES,
    PRESETS,
    RECIPE_GRPO,
    RECIPE_GRPO_V1,
    RECIPE_K,
    RECIPE_SELECTOR,
    RECIPE_START,
    RECIPE_WARMUP_STEPS,
    run_config,
)
from .reporting import command_line, source_fingerprint, to_jsonable, versions, write_results
from .rl import (
    RLStart,
    benchmark_start,
    make_selector,
    mode_policy,
    prepare_rl,
    run_mode,
    start_path,
)

__all__ = [
    # factories
    "make_demos", "make_book", "make_actor", "make_env", "make_warmup", "WarmupRun",
    "argmax_mode_tokens", "WORKER_GROUP_OFFSET",
    # RL starts and runs
    "make_selector", "mode_policy", "run_mode", "prepare_rl", "RLStart", "benchmark_start",
    "start_path",
    # presets
    "MODES", "MODE_SETTINGS", "RECIPE_GRPO", "RECIPE_GRPO_V1", "RECIPE_SELECTOR", "RECIPE_K",
    "RECIPE_WARMUP_STEPS", "RECIPE_START", "FEW_SHOT_START", "PRESETS", "run_config",
    # reporting and benchmark cells
    "versions", "source_fingerprint", "command_line", "to_jsonable", "write_results",
    "Grid", "Cell", "run_cells", "load_cells", "add_cell_arguments", "parse_shard",
    "default_out", "SCALES",
    # the examples' command line
    "parse_args_into",
]
