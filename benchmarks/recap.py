"""RECAP, RECAP with the selector's tokens, and GRPO, at an equal number of env interactions.

Every method starts from the same warm-up seed's start (``recipes.prepare_rl``, the
recipe's K=3 converged warm-up, the one the sample-efficiency grid starts from) and
collects the same rollouts per step: ``budget`` whole episodes per RECAP iteration or
GRPO step, from the train init states, with the recipe's sampling (a Gaussian of std 0.1
around the expected bin). So at every evaluation the methods have spent the same number
of episodes (their env steps differ only by how soon episodes succeed; the curves are
plotted against env steps).

* ``recap``: :func:`~torchrl_extoken.training.train_recap` without tokens, from the
  ``use_token=False`` warm-up policy with the advantage input added (which acts
  bit-identically until trained);
* ``recap_tokens``: the same with the token-conditioned warm-up policy, every rollout
  carrying its group's selector token, the selector trained by REINFORCE each iteration;
  evaluated with the selector's argmax token;
* ``grpo``: :func:`~torchrl_extoken.training.train_grpo` (the recipe's GRPO, no tokens)
  for as many steps as RECAP has iterations.

Evaluation is greedy on the eval init states, with ``I = 1`` for RECAP.

**The comparison, fixed before the cells ran** (also stated in RESULTS.md):

* *Primary*: final success of ``recap_tokens`` and of ``recap`` against ``grpo``, after
  the same ``iterations x budget`` episodes, on all 500 eval init states of spatial (50
  per task, the same states for every method), as paired differences over init states
  with a bootstrap over seeds (95% percentile interval). An interval above 0 says the
  RECAP variant is more sample-efficient here, below 0 less, else not resolved.
* *Secondary*: success against interactions (periodic evals on 20 init states per task),
  with bands over seeds; and ``recap_tokens`` against ``recap`` by the primary rule (do
  the tokens help RECAP).
* Seeds ``0, 1, 2``; seed ``s`` is the RL seed and the warm-up seed. None of these, nor
  RECAP's settings (:class:`~torchrl_extoken.training.RecapConfig`'s defaults), is tuned
  after the numbers.

Scales::

    small   spatial, tasks 0 and 2, budget 32, 3 iterations, seeds 0, 1 (a pipeline check)
    medium  spatial, all tasks, budget 128, 12 iterations, seeds 0, 1, 2, periodic evals
            every 3 iterations on 20 init states per task, a final paired eval on all 50

Usage::

    python benchmarks/recap.py --scale medium --shard 0/2 &
    python benchmarks/recap.py --scale medium --shard 1/2; wait
    python benchmarks/make_results.py
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

from torchrl_extoken.recipes import (
    RECIPE_GRPO,
    RECIPE_K,
    RECIPE_START,
    Grid,
    benchmark_start,
)
from torchrl_extoken.recipes.cells import grid_main
from torchrl_extoken.training import (
    GRPOConfig,
    evaluate_run,
    recap_config,
    train_grpo,
    train_recap,
)

BENCHMARK = "recap"
METHODS = ["recap_tokens", "recap", "grpo"]
#: the RECAP methods and the GRPOConfig.tokens each one runs
RECAP_TOKENS = {"recap": None, "recap_tokens": "selector"}


SCALES = {
    "small": dict(suite="spatial", tasks=[0, 2], budget=32, iterations=3, seeds=[0, 1],
                  eval_every=1, eval_init_states=4, final_eval_init_states=None,
                  demos_per_task=8, warmup_steps=300, K=RECIPE_K, recap={}),
    "medium": dict(suite="spatial", **RECIPE_START, budget=128, iterations=12,
                   seeds=[0, 1, 2], eval_every=3, eval_init_states=20,
                   final_eval_init_states=50, recap={}),
}


def make_grid(scale: str, spec: dict | None = None) -> Grid:
    """The method x seed grid of ``scale`` (or of an explicit ``spec``)."""
    s = SCALES[scale] if spec is None else spec
    settings = {k: v for k, v in s.items() if k not in ("seeds", "methods")}
    return Grid(BENCHMARK, {"seed": s["seeds"], "method": s.get("methods", METHODS)},
                {**settings, "grpo": RECIPE_GRPO})


def load_start(s: dict, seed: int, out: Path, progress: bool):
    """The RL start of warm-up ``seed``: the shared recipe cache where the settings are the
    recipe's (``recipes.benchmark_start``), else a cache under ``out``."""
    return benchmark_start(s, seed, out / "shared" / f"seed{seed}", progress=progress)


def make_cell_fn(out, progress: bool):
    """The cell function: one run of ``method`` with seed ``seed`` (RL and warm-up)."""
    starts = {}

    def run(cell) -> dict:
        s, p = cell.settings, cell.params
        if cell.seed not in starts:
            starts[cell.seed] = load_start(s, cell.seed, out, progress)
        start = starts[cell.seed]
        method = p["method"]
        base = GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["iterations"],
                          rollouts_per_step=s["budget"], eval_every=s["eval_every"],
                          eval_init_states=s["eval_init_states"], seed=cell.seed,
                          out=str(cell.scratch), progress=progress,
                          collector="single",  # one process per cell, one cell per core
                          **s["grpo"])
        selector = None
        if method == "grpo":
            config = base
            actor = copy.deepcopy(start.warmup.policies["baseline"])
            result = train_grpo(config, actor)
        else:
            tokens = RECAP_TOKENS[method]
            config = recap_config(base, steps=s["iterations"], tokens=tokens, **s["recap"])
            policy = start.warmup.policies["baseline" if tokens is None else "extoken"]
            actor = policy.with_advantage_input()
            selector = copy.deepcopy(start.selector) if tokens == "selector" else None
            result = train_recap(config, actor, selector, demos=start.demos,
                                 demo_tokens=start.book)
        evals = result.evals
        record = {
            "method": method,
            "final_success": evals[-1]["success"],
            "initial_success": evals[0]["success"],
            "curve": result.eval_curve(),
            "train_success": [h["train/success"] for h in result.history],
            "wall_time": result.wall_time,
            "episodes": s["iterations"] * s["budget"],
        }
        if method != "grpo":
            record["recap_history"] = {k: [h.get(k) for h in result.history]
                                       for k in ("data/rows", "data/positive", "value/mae",
                                                 "value/loss_last", "sft/loss_bc",
                                                 "selector/mean_reward", "selector/entropy")}
            record["recap_settings"] = {f.name: getattr(config, f.name)
                                        for f in dataclasses.fields(config)
                                        if f.name in ("sft_steps", "sft_batch_size", "lr",
                                                      "lr_floor", "indicator_dropout", "gamma",
                                                      "value_steps", "positive_fraction")}
        else:
            record["groups_kept"] = [h["train/groups_kept"] for h in result.history]
        if s.get("final_eval_init_states"):
            # all eval states, the same for every method: the paired primary comparison
            final = evaluate_run(actor, config, selector=selector, step=s["iterations"],
                                 n_init_states=s["final_eval_init_states"], episodes=True)
            record["final"] = final
            record["final_success"] = final["success"]
        return record

    return run


def main(argv=None) -> list[dict]:
    return grid_main(BENCHMARK, lambda args: make_grid(args.scale), make_cell_fn, argv,
                     description=__doc__.split("\n\n")[0])


if __name__ == "__main__":
    main()
