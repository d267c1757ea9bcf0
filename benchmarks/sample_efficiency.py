"""Sample efficiency: grpo, uniform and extoken at three rollout budgets per RL step.

The paper's claim: at 256 rollouts per step ExToken rivals GRPO at 512, and GRPO at 256
falls behind. Here every method starts from the same warm-up seed's start
(``recipes.prepare_rl``), runs the same RL steps with the same GRPO settings, and is
evaluated greedily on the eval init states every ``eval_every`` steps (``extoken`` with
the selector's argmax token, ``uniform`` with a uniform token per episode).

**The verdict, fixed before the medium grid ran** (also stated in RESULTS.md):

* *Primary*: final success of ExToken@256 against GRPO@256, and against GRPO@512, on
  all 500 eval init states of spatial (50 per task, the same states for every method),
  as paired differences over init states with a bootstrap over seeds (seeds resampled,
  then init states within each seed; 95% percentile interval). A difference whose
  interval lies above 0 is a win, below 0 a loss, else "not resolved".
* *Secondary*: interactions to reach GRPO@512's final success on the seed-mean curve,
  ExToken@256 against GRPO@512, as a ratio with a bootstrap interval over seeds.
* Seeds ``0, 1, 2``; seed ``s`` is the RL seed *and* the warm-up seed (demos, tokens,
  SFT and selector), so the spread over seeds includes SFT variance; the eval states are
  the eval split's first 50 per task. None of these is tuned after the numbers.

**The design change, fixed before its cells ran** (#19: "if ExToken trails GRPO at 256,
try a design change and rerun the 256 column"). After seeds 0 and 1 of the primary cells,
ExToken@256 was level with GRPO@256 (+0.003 [-0.040, +0.044]) and behind GRPO@512
(-0.033 [-0.070, +0.004]); its records showed fewer GRPO groups kept (~12 of 32 a step
against ~19 for GRPO@256), because one token per group makes a group's rollouts follow
one mode and succeed or fail together. The change: ``extoken_per_rollout``, ExToken with
one selector token per *rollout* (``token_assignment="per_rollout"``, every other setting
the recipe's). It is judged by the same rule as the primary comparison: paired final
success of extoken_per_rollout@256 against GRPO@256, GRPO@512 and ExToken@256, seeds
0, 1, 2, the same 500 eval states.

Each cell (method x budget x seed) writes ``<out>/cells/<name>.json`` as soon as it
finishes (``recipes.cells``); a rerun skips finished cells, and a cut cell resumes from
its own GRPO checkpoint. ``benchmarks/make_results.py`` turns the cells into
``benchmarks/RESULTS.md``.

Scales (budgets keep the paper's 1:2:4 ratio)::

    small   spatial, 4 tasks, budgets 64/128/256, 20 steps, 3 seeds, K=6 and a 3,000-step
            warm-up of seed 0 (the first, weak setting; ~90 min, 2 shards on 2 cores)
    medium  spatial, all tasks, 128/256/512, 40 steps, 3 seeds, the recipe's start (K=3,
            12,000 SFT steps) per warm-up seed, selector_only at 256, periodic evals on
            20 init states per task (the selector cells at 256 also sweep every token:
            the oracle and the selector's regret over RL steps), a final paired eval on
            all 50 per task                                  (~5 h on 2 cores, resumable)
    paper   as medium with 100 steps and periodic evals on all 50 init states per task

Usage::

    # the warm-up of every seed first (one seed per core; ~30 min per seed), then the grid
    python benchmarks/sample_efficiency.py --scale medium --prepare --shard 0/2 &
    python benchmarks/sample_efficiency.py --scale medium --prepare --shard 1/2; wait
    python benchmarks/sample_efficiency.py --scale medium --shard 0/2 &
    python benchmarks/sample_efficiency.py --scale medium --shard 1/2
    python benchmarks/make_results.py
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from torchrl_extoken.recipes import (
    MODE_SETTINGS,
    RECIPE_GRPO,
    RECIPE_START,
    Grid,
    benchmark_start,
    default_out,
    run_mode,
)
from torchrl_extoken.recipes.cells import grid_main
from torchrl_extoken.training import GRPOConfig, evaluate_run

BENCHMARK = "sample_efficiency"
METHODS = ["grpo", "uniform", "extoken"]
#: modes whose tokens come from the selector
SELECTOR_METHODS = ("extoken", "selector_only")
#: design changes tried on the medium grid: method -> (the training mode it runs, the
#: GRPOConfig fields it changes from the recipe's)
DESIGN_CHANGES = {"extoken_per_rollout": ("extoken", dict(token_assignment="per_rollout"))}


#: the RL settings every cell of a scale shares (recorded in each cell)
SCALES = {
    # 32/64/128 (results/archive/sample_efficiency_small_b32) moved no method beyond the
    # noise of 80 eval episodes; #9's learning needed ~50 rollouts per task per step
    # small is the record of the first, weak setting (K=6, 3,000 SFT steps), kept as run;
    # medium and paper start from the recipe's RL start (K=3, converged warm-up)
    "small": dict(suite="spatial", tasks=[0, 2, 5, 9], budgets=[64, 128, 256], steps=20,
                  seeds=[0, 1, 2], eval_every=5, eval_init_states=40, demos_per_task=50,
                  warmup_steps=3000, K=6),
    "medium": dict(suite="spatial", **RECIPE_START,
                   methods=[*METHODS, "selector_only", *DESIGN_CHANGES],
                   budgets=[128, 256, 512], steps=40, seeds=[0, 1, 2], eval_every=10,
                   eval_init_states=20, final_eval_init_states=50, warmup_seed="rl_seed",
                   selector_only_budgets=[256], oracle_budgets=[256]),
    "paper": dict(suite="spatial", **RECIPE_START, methods=[*METHODS, "selector_only"],
                  budgets=[128, 256, 512], steps=100, seeds=[0, 1, 2], eval_every=10,
                  eval_init_states=50, final_eval_init_states=50, warmup_seed="rl_seed",
                  selector_only_budgets=[256], oracle_budgets=[256]),
}

#: the run order of the medium and paper grids: the primary comparison's cells first
#: (ExToken@256, GRPO@256, GRPO@512 for every seed), then the rest of the 256 column,
#: then the design change at 256, then the rest of the 256 column, then the 128 column,
#: then the rest of the 512 column
_TIERS = [{("extoken", 256): 0, ("grpo", 256): 1, ("grpo", 512): 2},
          {("extoken_per_rollout", 256): 0},
          {("uniform", 256): 0, ("selector_only", 256): 1},
          {("grpo", 128): 0, ("extoken", 128): 1, ("uniform", 128): 2},
          {("extoken", 512): 0, ("uniform", 512): 1}]


def _priority(params: dict) -> tuple:
    key = (params["method"], params["budget"])
    for tier, members in enumerate(_TIERS):
        if key in members:
            return tier, params["seed"], members[key]
    return len(_TIERS), params["seed"], 0


def make_grid(scale: str, spec: dict | None = None) -> Grid:
    """The method x budget x seed grid of ``scale`` (or of an explicit ``spec``)."""
    s = SCALES[scale] if spec is None else spec
    settings = {k: v for k, v in s.items() if k not in ("budgets", "seeds", "methods")}
    methods = s.get("methods", METHODS)
    only = s.get("selector_only_budgets")

    def where(p):
        # selector_only and the design changes run only in the 256 column
        if p["method"] == "selector_only" or p["method"] in DESIGN_CHANGES:
            return only is None or p["budget"] in only
        return True

    return Grid(BENCHMARK, {"method": methods, "budget": s["budgets"], "seed": s["seeds"]},
                {**settings, "grpo": RECIPE_GRPO}, where=where,
                priority=_priority if "warmup_seed" in s else None)


def warmup_seeds(s: dict) -> list[int]:
    """The warm-up seeds a scale's cells start from (``warmup_seed="rl_seed"``: each RL seed's)."""
    return list(s["seeds"]) if s.get("warmup_seed") == "rl_seed" else [0]


def load_start(s: dict, seed: int, out: Path, progress: bool):
    """The RL start of warm-up ``seed``: the shared recipe cache where the settings are the
    recipe's (``recipes.benchmark_start``), else a cache under ``out``."""
    return benchmark_start(s, seed, out / "shared", progress=progress)


def make_cell_fn(out, progress: bool):
    """The cell function: one GRPO run of ``method`` at ``budget`` with RL seed ``seed``."""
    starts = {}

    def run(cell) -> dict:
        s, p = cell.settings, cell.params
        seed = cell.seed if s.get("warmup_seed") == "rl_seed" else 0
        if seed not in starts:
            starts[seed] = load_start(s, seed, out, progress)
        start = starts[seed]
        mode, changes = DESIGN_CHANGES.get(p["method"], (p["method"], {}))
        oracle = mode in SELECTOR_METHODS and p["budget"] in s.get("oracle_budgets", [])
        config = GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["steps"],
                            rollouts_per_step=p["budget"], eval_every=s["eval_every"],
                            eval_init_states=s["eval_init_states"], seed=cell.seed,
                            out=str(cell.scratch), progress=progress, eval_oracle=oracle,
                            collector="single",  # one process per cell, one cell per core
                            **{**s["grpo"], **changes})
        result, actor, selector = run_mode(mode, start.warmup, config, selector=start.selector)
        evals = result.evals
        record = {
            "final_success": evals[-1]["success"],
            "initial_success": evals[0]["success"],
            "curve": result.eval_curve(),
            "train_success": [h["train/success"] for h in result.history],
            "groups_kept": [h["train/groups_kept"] for h in result.history],
            "wall_time": result.wall_time,
            "selector_warmup_accuracy": start.selector_warmup.train_accuracy,
            "warmup_seed": seed,
            "mode": mode,
            "design_change": changes,
        }
        selector_keys = [k for k in ("train/token_entropy", "selector/mean_reward",
                                     "selector/entropy", "selector/num_records")
                         if any(k in h for h in result.history)]
        if selector_keys:  # what the selector did, step by step (None: no update that step)
            record["selector_history"] = {k: [h.get(k) for h in result.history]
                                          for k in selector_keys}
        if oracle:
            record["oracle_curve"] = {"steps": [e["step"] for e in evals],
                                      "oracle": [e["oracle"] for e in evals],
                                      "success": [e["success"] for e in evals],
                                      "token_success": [e["token_success"] for e in evals]}
        if s.get("final_eval_init_states"):
            # all eval states, the same for every method: the paired primary comparison
            final = evaluate_run(actor, dataclasses.replace(config, **MODE_SETTINGS[mode]),
                                 selector=selector, step=s["steps"],
                                 n_init_states=s["final_eval_init_states"], episodes=True,
                                 oracle=mode in SELECTOR_METHODS)
            record["final"] = final
            record["final_success"] = final["success"]
        return record

    return run


def prepare(scale: str, shard=None, progress: bool = False) -> None:
    """Builds the RL start of every warm-up seed of ``scale`` (shard ``i/n``: every n-th seed)."""
    s = SCALES[scale]
    seeds = warmup_seeds(s)
    if shard is not None:
        seeds = seeds[shard[0]::shard[1]]
    out = Path(default_out(BENCHMARK, scale))
    for seed in seeds:
        start = load_start(s, seed, out, progress)
        print(f"prepared warm-up seed {seed}: selector warm-up accuracy "
              f"{start.selector_warmup.train_accuracy:.3f}", flush=True)


def main(argv=None) -> list[dict]:
    def add_arguments(parser):
        parser.add_argument("--prepare", action="store_true",
                            help="only build the warm-up of every seed the cells start from")

    def before_cells(args, parser):
        if args.prepare:
            prepare(args.scale, args.shard, args.progress)
            return []
        return None

    return grid_main(BENCHMARK, lambda args: make_grid(args.scale), make_cell_fn, argv,
                     description=__doc__.split("\n\n")[0], add_arguments=add_arguments,
                     before_cells=before_cells)


if __name__ == "__main__":
    main()
