"""K ablation: ExToken with K = 3, 6 and 10 exploration tokens per task.

The paper reports stable results for K in {3, 6, 10}. Each K gets its own tokens,
token-conditioned warm-up and selector (``recipes.prepare_rl(K=...)``, cached in
``<out>/shared``); then the ``extoken`` mode runs the same GRPO steps at one budget per
seed. A cell records the greedy eval success before and after RL (the selector's argmax
token) and the oracle: the best of the K fixed tokens per eval episode after RL, an
upper bound on what a selector can pick.

Usage::

    python benchmarks/k_ablation.py --scale small
    python benchmarks/make_results.py
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl_extoken.evaluation import evaluate_tokens
from torchrl_extoken.recipes import (
    RECIPE_GRPO,
    RECIPE_WARMUP_STEPS,
    Grid,
    prepare_rl,
    run_mode,
)
from torchrl_extoken.recipes.cells import grid_main
from torchrl_extoken.training import GRPOConfig

BENCHMARK = "k_ablation"
KS = [3, 6, 10]

SCALES = {
    "small": dict(suite="spatial", tasks=[0, 2, 5, 9], budget=64, steps=15, seeds=[0, 1, 2],
                  eval_every=5, eval_init_states=20, demos_per_task=50, warmup_steps=3000),
    # small: the record of the first, short warm-up (kept as run); medium and paper use
    # the recipe's converged warm-up
    "medium": dict(suite="spatial", tasks=None, budget=256, steps=40, seeds=[0, 1, 2],
                   eval_every=10, eval_init_states=20, demos_per_task=50,
                   warmup_steps=RECIPE_WARMUP_STEPS),
    "paper": dict(suite="spatial", tasks=None, budget=512, steps=100, seeds=[0, 1, 2],
                  eval_every=10, eval_init_states=50, demos_per_task=50,
                  warmup_steps=RECIPE_WARMUP_STEPS),
}


def make_grid(scale: str, spec: dict | None = None) -> Grid:
    """The K x seed grid of ``scale`` (or of an explicit ``spec``)."""
    s = SCALES[scale] if spec is None else spec
    settings = {k: v for k, v in s.items() if k not in ("seeds", "Ks")}
    return Grid(BENCHMARK, {"K": s.get("Ks", KS), "seed": s["seeds"]},
                {**settings, "grpo": RECIPE_GRPO})


def make_cell_fn(out: Path, progress: bool):
    """The cell function: extoken GRPO with ``K`` tokens and RL seed ``seed``."""
    starts = {}

    def run(cell) -> dict:
        s, p = cell.settings, cell.params
        if p["K"] not in starts:  # one warm-up per K, shared by its seeds
            starts[p["K"]] = prepare_rl(
                s["suite"], tasks=s["tasks"], demos_per_task=s["demos_per_task"], K=p["K"],
                warmup_steps=s["warmup_steps"], seed=0, baseline=False,
                path=out / "shared", progress=progress)
        start = starts[p["K"]]
        config = GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["steps"],
                            rollouts_per_step=s["budget"], eval_every=s["eval_every"],
                            eval_init_states=s["eval_init_states"], seed=cell.seed,
                            out=str(cell.scratch), progress=progress,
                            collector="single",  # one collector for every mode and cell
                            **s["grpo"])
        result, actor, _ = run_mode("extoken", start.warmup, config, selector=start.selector)
        actor.set_distribution(decoding="mean")
        sweep = evaluate_tokens(actor, s["suite"], tasks=s["tasks"],
                                n_init_states=s["eval_init_states"], seed=cell.seed,
                                progress=False)
        oracle = torch.stack([r.success for r in sweep.results]).amax(0).float().mean()
        evals = result.evals
        return {
            "final_success": evals[-1]["success"],
            "initial_success": evals[0]["success"],
            "oracle_success": float(oracle),
            "curve": result.eval_curve(),
            "effective_K": [start.book.num_tokens(t) for t in start.book.tasks],
            "selector_warmup_accuracy": start.selector_warmup.train_accuracy,
            "wall_time": result.wall_time,
        }

    return run


def main(argv=None) -> list[dict]:
    return grid_main(BENCHMARK, lambda args: make_grid(args.scale), make_cell_fn, argv,
                     description=__doc__.split("\n\n")[0])


if __name__ == "__main__":
    main()
