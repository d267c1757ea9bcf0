"""Sample efficiency: grpo, uniform and extoken at three rollout budgets per RL step.

The paper's claim: at 256 rollouts per step ExToken rivals GRPO at 512, and GRPO at 256
falls behind. Here every method starts from the same warm-up (one per K, shared by all
cells: ``recipes.prepare_rl``), runs the same RL steps with the same GRPO settings, and
is evaluated greedily on the eval init states every ``eval_every`` steps (``extoken``
with the selector's argmax token, ``uniform`` with a uniform token per episode).

Each cell (method x budget x seed) writes ``<out>/cells/<name>.json`` as soon as it
finishes (``recipes.cells``); a rerun skips finished cells, and a cut cell resumes from
its own GRPO checkpoint. ``benchmarks/make_results.py`` turns the cells into
``benchmarks/RESULTS.md``: success against interactions and against RL steps with 95%
CI bands, final success, and interactions-to-threshold ratios against GRPO.

Scales (budgets keep the paper's 1:2:4 ratio)::

    small   spatial, 4 tasks, budgets 64/128/256, 20 steps, 3 seeds, K=6 and a 3,000-step
            warm-up (the first, weak setting; ~90 min, 2 shards on 2 cores)
    medium  spatial, all tasks, 128/256/512, 40 steps, 3 seeds, the recipe's start (K=3,
            12,000 SFT steps)                                        (several runs)
    paper   spatial, all tasks, 128/256/512, 100 steps, 3 seeds, the recipe's start

Usage::

    python benchmarks/sample_efficiency.py --scale small
    # or one process per core, filling the same folder:
    python benchmarks/sample_efficiency.py --scale small --shard 0/2 &
    python benchmarks/sample_efficiency.py --scale small --shard 1/2
    python benchmarks/make_results.py
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchrl_extoken.recipes import (
    RECIPE_GRPO,
    RECIPE_K,
    RECIPE_WARMUP_STEPS,
    Grid,
    add_cell_arguments,
    default_out,
    prepare_rl,
    run_cells,
    run_mode,
)
from torchrl_extoken.training import GRPOConfig

BENCHMARK = "sample_efficiency"
METHODS = ["grpo", "uniform", "extoken"]

#: the RL settings every cell of a scale shares (recorded in each cell)
SCALES = {
    # 32/64/128 (results/archive/sample_efficiency_small_b32) moved no method beyond the
    # noise of 80 eval episodes; #9's learning needed ~50 rollouts per task per step
    # small is the record of the first, weak setting (K=6, 3,000 SFT steps), kept as run;
    # medium and paper start from the recipe's RL start (K=3, converged warm-up)
    "small": dict(suite="spatial", tasks=[0, 2, 5, 9], budgets=[64, 128, 256], steps=20,
                  seeds=[0, 1, 2], eval_every=5, eval_init_states=40, demos_per_task=50,
                  warmup_steps=3000, K=6),
    "medium": dict(suite="spatial", tasks=None, budgets=[128, 256, 512], steps=40,
                   seeds=[0, 1, 2], eval_every=10, eval_init_states=20, demos_per_task=50,
                   warmup_steps=RECIPE_WARMUP_STEPS, K=RECIPE_K),
    "paper": dict(suite="spatial", tasks=None, budgets=[128, 256, 512], steps=100,
                  seeds=[0, 1, 2], eval_every=10, eval_init_states=50, demos_per_task=50,
                  warmup_steps=RECIPE_WARMUP_STEPS, K=RECIPE_K),
}


def make_grid(scale: str, spec: dict | None = None) -> Grid:
    """The method x budget x seed grid of ``scale`` (or of an explicit ``spec``)."""
    s = SCALES[scale] if spec is None else spec
    settings = {k: v for k, v in s.items() if k not in ("budgets", "seeds")}
    return Grid(BENCHMARK, {"method": METHODS, "budget": s["budgets"], "seed": s["seeds"]},
                {**settings, "grpo": RECIPE_GRPO})


def make_cell_fn(out, progress: bool):
    """The cell function: one GRPO run of ``method`` at ``budget`` with RL seed ``seed``."""
    starts = {}

    def run(cell) -> dict:
        s = cell.settings
        if "start" not in starts:  # one warm-up for every cell (the warm-up seed is 0)
            starts["start"] = prepare_rl(
                s["suite"], tasks=s["tasks"], demos_per_task=s["demos_per_task"],
                K=s.get("K", RECIPE_K),
                warmup_steps=s["warmup_steps"], seed=0, path=out / "shared",
                progress=progress)
        start = starts["start"]
        p = cell.params
        config = GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["steps"],
                            rollouts_per_step=p["budget"], eval_every=s["eval_every"],
                            eval_init_states=s["eval_init_states"], seed=cell.seed,
                            out=str(cell.scratch), progress=progress,
                            collector="single",  # one collector for every mode and cell
                            **s["grpo"])
        result, _, _ = run_mode(p["method"], start.warmup, config, selector=start.selector)
        evals = result.evals
        return {
            "final_success": evals[-1]["success"],
            "initial_success": evals[0]["success"],
            "curve": result.eval_curve(),
            "train_success": [h["train/success"] for h in result.history],
            "groups_kept": [h["train/groups_kept"] for h in result.history],
            "wall_time": result.wall_time,
            "selector_warmup_accuracy": start.selector_warmup.train_accuracy,
        }

    return run


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_cell_arguments(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(default_out(BENCHMARK, args.scale) if args.out is None else args.out)
    grid = make_grid(args.scale)
    return run_cells(grid, make_cell_fn(out, args.progress), out, scale=args.scale,
                     argv=argv, progress=args.progress, shard=args.shard)


if __name__ == "__main__":
    main()
