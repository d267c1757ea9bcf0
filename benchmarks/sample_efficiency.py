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

**The few-shot grid (#33), fixed before its first cell** (``--scale fewshot``; also stated
in RESULTS.md by ``benchmarks/report/fewshot.py``, which holds the rule's text):

* *Start*: the paper's few-shot start (``recipes.FEW_SHOT_START``: K=3, the SFT on 2 demos
  per cluster, 2,000 steps, expected-value decoding), spatial, all 10 tasks; the warm-up
  seed is the RL seed. #31's few-shot climb (T2: GRPO@512 from this start, 3 seeds,
  +0.123 in 100 steps: +19.4, +9.0, +8.4 points) came out below +20 points; it is still the
  start where RL climbed most (+8.4 points at step 60, against +7.0 from the recipe's
  start: +6.2, +9.6, +5.2), so the grid runs from it, as #33 asks in that case.
* *RL*: ``RECIPE_GRPO`` as #31 left it (``RECIPE_GRPO_V1``), one process per cell, one
  cell per core (``collector="single"``).
* *Arms*: primary ``grpo``@256, ``grpo``@512 and the ExToken arm ``extoken_recipe``@256
  (mode ``extoken`` with ``RECIPE_SELECTOR``: one selector token per rollout, the
  same-state baseline, temperature 1, entropy 0.05, 5 Adam steps at 3e-4, updated every
  5 RL steps); secondary, 3 seeds: ``extoken_recipe``@512 and ``uniform``@256 (the
  control for "any token helps").
* *The selector's warm-up at this start*: ``recipes.make_selector``'s cross-entropy on the
  cluster labels of all 50 demos per task (the selector reads only the initial
  observation, so it uses every demo's label even though the policy's SFT saw 6 per task).
* *Steps*: 60, or 100 if GRPO@512's seed mean from this start rises by more than 2 points
  between steps 40 and 60. Decided before the pilot: 100 (0.379 -> 0.412, :data:`FEWSHOT_STEPS`). The grid's pilot has no GRPO@512 cell, so the rule reads
  #31's T2 cells (``results/rl_climb/medium/cells/suite=spatial__start=fewshot__*``: the
  same arm, the same starts, 3 seeds, greedy on all 500 eval states every 20 steps).
* *The peer protocol, once* (#33's point 4; added with the grid's first run, before any
  cell finished): ``grpo_peer``@512 and ``extoken_recipe_peer``@512, seed 0, the same
  arms trained on the 50 eval init states per task they are evaluated on
  (``train_split="eval"``), as SimpleVLA-RL and RIPT-VLA report; they run last, count in
  the cost, and are reported apart, labelled, never in the verdict.
* *Evals*: greedy on 20 eval states per task every 10 steps; oracle sweeps (every token,
  best per state) for the ExToken arm only, every 20 steps (``eval_oracle_every``); the
  final eval on all 500 eval states, paired across methods.
* *Seeds*: a pilot first, seeds 0 and 1 of ``grpo``@256 and ``extoken_recipe``@256 (the
  first cells in the run order). From its paired final outcomes
  (``analysis.seeds_for_power``: the seed-level spread, floored by the eval noise; a
  two-sided paired t-test at 5%), the seeds for 80% power against a 3-point paired
  difference at 256; the primary arms run ``max(that, 5)`` seeds (``--primary-seeds``),
  the pilot cells count. The estimate, measured on 2026-12-22 from the pilot's four cells
  (RESULTS.md renders it from them): paired difference -0.009, sd of one seed's paired
  difference 0.020 (the seed spread 0.016, floored by the eval noise 0.020), so **6 seeds**
  for 80% power against 0.03 (:data:`FEWSHOT_PRIMARY_SEEDS`, the grid's default since).
* *The verdict*: primary (a) GRPO@512's interactions to reach its own final success over
  the ExToken arm@256's interactions to reach it (seed-mean curves of the periodic evals;
  > 1: ExToken needs fewer), with a bootstrap interval over seeds, a draw in which the
  ExToken arm never reaches it counting as 0; (b) final success of the ExToken arm@256
  against GRPO@256, paired over the 500 eval states, bootstrap over seeds (seeds, then
  states). Secondary: the ExToken arm@512 against GRPO@512, final, paired the same way;
  curve areas (mean periodic eval success over the RL steps). An interval of (b) above 0
  is a win, below 0 a loss, else not resolved; (a) is a win where its interval lies
  above 1.
* *Cost target*: <= 6 machine-hours for the whole grid on a machine whose B=512 step takes
  ~12 s, scaled by this machine's B=512 step timed in the same session (#31's T2 cells).
  Cut before the grid: one shard per core with a single-process collector, oracle sweeps
  only for the ExToken arm and only every 20 steps, periodic evals on 20 states per task.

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
    fewshot the few-shot grid above (#33): spatial, all tasks, the few-shot start per seed,
            the primary arms at 256/512 on --primary-seeds seeds, the secondary on 3,
            the peer protocol's two arms at 512 on seed 0

Usage::

    # the warm-up of every seed first (one seed per core; ~30 min per seed), then the grid
    python benchmarks/sample_efficiency.py --scale medium --prepare --shard 0/2 &
    python benchmarks/sample_efficiency.py --scale medium --prepare --shard 1/2; wait
    python benchmarks/sample_efficiency.py --scale medium --shard 0/2 &
    python benchmarks/sample_efficiency.py --scale medium --shard 1/2
    python benchmarks/make_results.py

    # the few-shot grid: the pilot cells ran first; the primary arms now run the power
    # estimate's seeds (FEWSHOT_PRIMARY_SEEDS; --primary-seeds N overrides), cells are kept
    python benchmarks/sample_efficiency.py --scale fewshot --shard 0/2 &
    python benchmarks/sample_efficiency.py --scale fewshot --shard 1/2
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

from torchrl_extoken.analysis import rollout_diversity
from torchrl_extoken.evaluation import evaluate_tokens, token_following
from torchrl_extoken.recipes import (
    FEW_SHOT_START,
    MODE_SETTINGS,
    RECIPE_GRPO,
    RECIPE_SELECTOR,
    RECIPE_START,
    Grid,
    benchmark_start,
    default_out,
    mode_policy,
    run_mode,
)
from torchrl_extoken.recipes.cells import grid_main
from torchrl_extoken.training import GRPOConfig, evaluate_run
from torchrl_extoken.training.run_common import configure_actor

BENCHMARK = "sample_efficiency"
METHODS = ["grpo", "uniform", "extoken"]
#: modes whose tokens come from the selector
SELECTOR_METHODS = ("extoken", "selector_only")
#: design changes tried on the medium grid: method -> (the training mode it runs, the
#: GRPOConfig fields it changes from the recipe's)
DESIGN_CHANGES = {"extoken_per_rollout": ("extoken", dict(token_assignment="per_rollout")),
                  # the few-shot grid's ExToken arm: the recipe's selector training
                  "extoken_recipe": ("extoken", dict(RECIPE_SELECTOR)),
                  # the few-shot grid's peer protocol (#33, point 4): the same two arms,
                  # trained on the eval init states they are evaluated on
                  "grpo_peer": ("grpo", dict(train_split="eval")),
                  "extoken_recipe_peer": ("extoken", dict(RECIPE_SELECTOR, train_split="eval"))}
#: the few-shot grid's arms, as (method, budget): the primary ones run the power
#: estimate's seeds, the secondary ones SECONDARY_SEEDS
FEWSHOT_PRIMARY = [["grpo", 256], ["grpo", 512], ["extoken_recipe", 256]]
FEWSHOT_SECONDARY = [["extoken_recipe", 512], ["uniform", 256]]
#: the peer protocol, once (PEER_SEEDS seed): GRPO and the ExToken arm at 512, trained and
#: evaluated on the same 50 eval init states per task, as SimpleVLA-RL and RIPT-VLA report
FEWSHOT_PEER = [["grpo_peer", 512], ["extoken_recipe_peer", 512]]
PEER_SEEDS = 1
#: the pilot: the cells the power estimate reads (they count in the analysis)
FEWSHOT_PILOT = {"arms": [["grpo", 256], ["extoken_recipe", 256]], "seeds": [0, 1]}
#: the primary arms' seeds before the estimate, and at least
MIN_PRIMARY_SEEDS = 5
#: the primary arms' seeds by the pilot's power estimate (the docstring; RESULTS.md's
#: "Power estimate" line; tests/test_sample_efficiency.py checks it against the committed
#: pilot cells)
FEWSHOT_PRIMARY_SEEDS = 6
SECONDARY_SEEDS = 3
#: the few-shot grid's RL steps, by the docstring's rule (:func:`fewshot_steps_rule` over
#: #31's T2 cells), decided on 2026-12-22 before any of the grid's cells: GRPO@512's seed
#: mean rose from 0.379 at step 40 to 0.412 at step 60 (seeds 0, 1, 2: 0.368 -> 0.372,
#: 0.400 -> 0.452, 0.370 -> 0.412), +3.3 points > 2, so 100 steps
#: (tests/test_sample_efficiency.py checks it against the committed cells)
FEWSHOT_STEPS = 100
#: where the rule reads #31's T2 cells: GRPO@512 from the few-shot start, held-out protocol
T2_CELLS = Path("results/rl_climb/medium/cells")
T2_PATTERN = "suite=spatial__start=fewshot__protocol=held_out__lever=v1__seed=*.json"


def fewshot_steps_rule(cells_dir=T2_CELLS, seeds=(0, 1, 2)) -> dict:
    """The few-shot grid's steps: 100 if GRPO@512's seed mean rises > 2 points from step 40
    to step 60 in #31's T2 cells, else 60.

    Returns ``{"steps", "mean_40", "mean_60", "seeds"}``.

    Raises:
        ValueError: where a seed's T2 cell is missing or has no eval at step 40 or 60.

    Example:
        >>> fewshot_steps_rule()["steps"] in (60, 100)  # doctest: +SKIP
        True
    """
    import json

    found = {}
    for path in sorted(Path(cells_dir).glob(T2_PATTERN)):
        record = json.loads(path.read_text())
        curve = record["result"]["curve"]
        found[record["seed"]] = dict(zip(curve["steps"], curve["success"]))
    missing = [s for s in seeds if s not in found or not {40, 60} <= set(found[s])]
    if missing:
        raise ValueError(f"fewshot_steps_rule() needs #31's T2 cells ({cells_dir}/{T2_PATTERN}) "
                         f"with evals at steps 40 and 60 for seeds {list(seeds)}; missing for "
                         f"seeds {missing}.")
    mean_40 = sum(found[s][40] for s in seeds) / len(seeds)
    mean_60 = sum(found[s][60] for s in seeds) / len(seeds)
    return {"steps": 100 if mean_60 - mean_40 > 0.02 else 60, "mean_40": mean_40,
            "mean_60": mean_60, "seeds": list(seeds)}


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
                   methods=[*METHODS, "selector_only", "extoken_per_rollout"],
                   budgets=[128, 256, 512], steps=40, seeds=[0, 1, 2], eval_every=10,
                   eval_init_states=20, final_eval_init_states=50, warmup_seed="rl_seed",
                   selector_only_budgets=[256], oracle_budgets=[256]),
    "paper": dict(suite="spatial", **RECIPE_START, methods=[*METHODS, "selector_only"],
                  budgets=[128, 256, 512], steps=100, seeds=[0, 1, 2], eval_every=10,
                  eval_init_states=50, final_eval_init_states=50, warmup_seed="rl_seed",
                  selector_only_budgets=[256], oracle_budgets=[256]),
    # #33: see the docstring; steps from the rule there (T2's GRPO@512 seed mean)
    "fewshot": dict(suite="spatial", **FEW_SHOT_START,
                    methods=["grpo", "extoken_recipe", "uniform", "grpo_peer",
                             "extoken_recipe_peer"], budgets=[256, 512],
                    steps=FEWSHOT_STEPS, seeds=list(range(FEWSHOT_PRIMARY_SEEDS)), eval_every=10,
                    eval_init_states=20, final_eval_init_states=50, warmup_seed="rl_seed",
                    oracle_budgets=[256, 512], eval_oracle_every=20,
                    arms={"primary": FEWSHOT_PRIMARY, "secondary": FEWSHOT_SECONDARY,
                          "peer": FEWSHOT_PEER},
                    secondary_seeds=SECONDARY_SEEDS, peer_seeds=PEER_SEEDS,
                    why=dict(init_states=4, repeats=4, following_init_states=10)),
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


def _fewshot_priority(params: dict) -> tuple:
    """The pilot first, then GRPO@512 and the other primary seeds, then the secondary arms,
    then the peer protocol."""
    arm, seed = [params["method"], params["budget"]], params["seed"]
    if arm in FEWSHOT_PILOT["arms"] and seed in FEWSHOT_PILOT["seeds"]:
        return 0, seed, FEWSHOT_PILOT["arms"].index(arm)
    if arm in FEWSHOT_PRIMARY:
        return 1, seed, FEWSHOT_PRIMARY.index(arm)
    if arm in FEWSHOT_SECONDARY:
        return 2, seed, FEWSHOT_SECONDARY.index(arm)
    return 3, seed, FEWSHOT_PEER.index(arm) if arm in FEWSHOT_PEER else 0


def make_grid(scale: str, spec: dict | None = None, primary_seeds: int | None = None) -> Grid:
    """The method x budget x seed grid of ``scale`` (or of an explicit ``spec``).

    ``primary_seeds`` (the few-shot grid only): the primary arms' seeds, at least
    :data:`MIN_PRIMARY_SEEDS`; None: the scale's (the power estimate's,
    :data:`FEWSHOT_PRIMARY_SEEDS`).
    """
    s = dict(SCALES[scale] if spec is None else spec)
    arms = s.get("arms")
    if arms is not None:
        if s.get("steps") is None:
            raise ValueError("The few-shot grid's steps are not decided yet: FEWSHOT_STEPS is "
                             "set by fewshot_steps_rule() once #31's T2 cells reach step 60 on "
                             "every seed (see the docstring).")
        n = len(s["seeds"]) if primary_seeds is None else int(primary_seeds)
        if n < MIN_PRIMARY_SEEDS:
            raise ValueError(f"primary_seeds must be >= {MIN_PRIMARY_SEEDS} (#33: no fewer than "
                             f"5, and at least the power estimate's), got {primary_seeds!r}.")
        s["seeds"] = list(range(max(n, s["secondary_seeds"])))
    settings = {k: v for k, v in s.items() if k not in ("budgets", "seeds", "methods")}
    methods = s.get("methods", METHODS)
    only = s.get("selector_only_budgets")

    def where(p):
        if arms is not None:  # the few-shot grid: its arms, each on its own seeds
            arm = [p["method"], p["budget"]]
            return any(arm in [list(a) for a in arms.get(kind, [])] and p["seed"] < seeds
                       for kind, seeds in (("primary", n), ("secondary", s["secondary_seeds"]),
                                           ("peer", s.get("peer_seeds", 0))))
        # selector_only and the design changes run only in the 256 column
        if p["method"] == "selector_only" or p["method"] in DESIGN_CHANGES:
            return only is None or p["budget"] in only
        return True

    return Grid(BENCHMARK, {"method": methods, "budget": s["budgets"], "seed": s["seeds"]},
                {**settings, "grpo": RECIPE_GRPO}, where=where,
                priority=_fewshot_priority if arms is not None
                else _priority if "warmup_seed" in s else None)


def warmup_seeds(s: dict) -> list[int]:
    """The warm-up seeds a scale's cells start from (``warmup_seed="rl_seed"``: each RL seed's)."""
    return list(s["seeds"]) if s.get("warmup_seed") == "rl_seed" else [0]


def load_start(s: dict, seed: int, out: Path, progress: bool):
    """The RL start of warm-up ``seed``: the shared recipe cache where the settings are the
    recipe's (``recipes.benchmark_start``), else a cache under ``out``."""
    return benchmark_start(s, seed, out / "shared", progress=progress)


def why_records(actor, selector, mode: str, config: GRPOConfig, start, why: dict) -> dict:
    """#33's "why, from the records": what the policy does now, beyond its success.

    * ``diversity``: :func:`~torchrl_extoken.analysis.rollout_diversity` of the policy's
      sampled rollouts (its RL rollout distribution, the mode's tokens) on the first
      ``why["init_states"]`` train states per task, ``why["repeats"]`` each (the selector
      draws at its RL temperature and epsilon): similarity
      and mode entropy over all and over successful rollouts, success per executed mode;
    * ``following`` (token-conditioned modes): token following over the fixed-token
      sweep on the first ``why["following_init_states"]`` eval states per task, greedy
      (:func:`~torchrl_extoken.evaluation.token_following`, feasible tokens), and the
      sweep's success per token.
    """
    run = dataclasses.replace(config, **MODE_SETTINGS[mode])
    previous = actor.decoding
    configure_actor(actor, run)  # the distribution RL collected with
    tokens = run.tokens
    if run.tokens == "selector":  # the selector's draws as RL made them
        tokens = copy.deepcopy(selector)
        tokens.set_temperature(run.selector.temperature)
        tokens.set_epsilon(run.selector.epsilon)
    record = {"diversity": rollout_diversity(actor, run.suite, start.book, start.demos,
                                             tokens=tokens, n_init_states=why["init_states"],
                                             repeats=why["repeats"], tasks=run.tasks)}
    if run.tokens is not None:
        actor.set_distribution(decoding=run.eval_decoding)
        sweep = evaluate_tokens(actor, run.suite, split="eval", tasks=run.tasks,
                                n_init_states=why["following_init_states"], seed=run.seed,
                                record_paths=True, progress=False)
        follow = token_following(sweep, start.book, start.demos)
        record["following"] = {"following": follow.following, "n_counted": follow.n_counted,
                               "success_per_token": sweep.success.float().mean((1, 2)).tolist()}
    actor.set_distribution(decoding=previous)
    return record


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
                            eval_oracle_every=s.get("eval_oracle_every", 0) if oracle else 0,
                            collector="single",  # one process per cell, one cell per core
                            **{**s["grpo"], **changes})
        why_before = None
        if s.get("why"):  # the start's behaviour, to compare the trained policy's with
            why_before = why_records(copy.deepcopy(mode_policy(mode, start.warmup)),
                                     start.selector, mode, config, start, s["why"])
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
            swept = [e for e in evals if "oracle" in e]  # eval_oracle_every thins them out
            record["oracle_curve"] = {"steps": [e["step"] for e in swept],
                                      "oracle": [e["oracle"] for e in swept],
                                      "success": [e["success"] for e in swept],
                                      "token_success": [e["token_success"] for e in swept]}
        if s.get("final_eval_init_states"):
            # all eval states, the same for every method: the paired primary comparison
            final = evaluate_run(actor, dataclasses.replace(config, **MODE_SETTINGS[mode]),
                                 selector=selector, step=s["steps"],
                                 n_init_states=s["final_eval_init_states"], episodes=True,
                                 oracle=mode in SELECTOR_METHODS)
            record["final"] = final
            record["final_success"] = final["success"]
        if why_before is not None:
            record["why"] = {"start": why_before,
                             "end": why_records(actor, selector, mode, config, start, s["why"])}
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
        parser.add_argument("--primary-seeds", type=int, default=None,
                            help=f"--scale fewshot: the primary arms' seeds (the power "
                                 f"estimate's, at least {MIN_PRIMARY_SEEDS})")

    def before_cells(args, parser):
        if args.prepare:
            prepare(args.scale, args.shard, args.progress)
            return []
        return None

    return grid_main(BENCHMARK, lambda args: make_grid(args.scale,
                                                       primary_seeds=args.primary_seeds),
                     make_cell_fn, argv,
                     description=__doc__.split("\n\n")[0], add_arguments=add_arguments,
                     before_cells=before_cells)


if __name__ == "__main__":
    main()
