"""Selector learning: does REINFORCE move the token selector toward the best token?

Mode ``selector_only``: the recipe's start (K=3, the 12,000-step warm-up, the selector
warmed up on the demos' clusters), GRPO's policy update switched off
(``GRPOConfig(update_policy=False)``: the policy stays bit-identical), and only
REINFORCE on the selector, at 256 rollouts x 20 steps. Each *variant* is one schedule or
lever of the selector's training; each runs with 3 RL seeds from the same start.

**The reference** (``--reference``, run once; the policy is frozen, so it holds for
every cell) measures on all 500 eval layouts of spatial (10 tasks x 50 eval init states):

* the greedy success of every token on every layout (the deployed, expected-value
  action): a selector's greedy eval success is a lookup in it, which the cells check
  against their own evaluations;
* the *sampled* success probability ``p_k(s)`` of every token on every layout, from 8
  rollouts with the RL's rollout distribution (Gaussian, std 0.1): what REINFORCE sees.
  The reachable value of token choice is ``E_s[max_k p_k(s)]``; a max over noisy
  estimates is biased upward, so the report also gives the held-out version (choose the
  token on 4 rollouts, score it on the other 4, both ways), and the best token per
  *task* (is the best token predictable from s0 at all, beyond the task?).

**Primary metric, fixed before the run:** the fraction of the sampled gap closed,
``(E[p_sel_end] - E[p_sel_start]) / (E_heldout[max_k p_k] - E[p_sel_start])``, where
``p_sel`` is ``p`` of the selector's argmax token per eval layout at the first and last
evaluation; mean over the 3 seeds, with a 95% t interval over seeds (the page's convention). The issue's
target: at least half the gap closed, and the greedy eval success (500 episodes, paired
by layout) never below its start. Secondary: greedy eval success against RL steps, and
the selector's sampling entropy.

**Token following under RL** (``--following``): per-rollout tokens put several tokens in
one GRPO group, so GRPO's advantage also pushes a blocked token's rollouts toward
whatever succeeds, which could teach the policy to ignore its token. With the policy
*updated* (mode ``extoken``), one run per token assignment measures token following
(:func:`~torchrl_extoken.evaluation.token_following`, feasible tokens, 20 eval init states
per task) before and after RL. (``selector_only`` leaves the policy bit-identical, so its
following cannot move.)

Usage::

    python benchmarks/selector_learning.py --reference          # once (~15 min)
    python benchmarks/selector_learning.py --following          # ~30 min
    python benchmarks/selector_learning.py --shard 0/2 &        # the cells, one per core
    python benchmarks/selector_learning.py --shard 1/2
    python benchmarks/make_results.py
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch

from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.recipes import (
    RECIPE_GRPO,
    RECIPE_SELECTOR,
    Grid,
    make_selector,
    prepare_rl,
    start_path,
)
from torchrl_extoken.recipes.cells import cell_out, grid_main
from torchrl_extoken.training import GRPOConfig, config_record, train_grpo
from torchrl_extoken.utils import atomic_write_json

BENCHMARK = "selector_learning"
START_PATH = start_path("spatial")

#: each variant: GRPOConfig overrides, plus the selector warm-up's label smoothing
VARIANTS = {
    # the paper's schedule: one token per group, per-task baseline, T=2, update every 5
    "paper": dict(token_assignment="per_group", selector_baseline="task",
                  selector_temperature=2.0, selector_every=5),
    # the second probe: a sharper, more often updated selector
    "t1_every1": dict(token_assignment="per_group", selector_baseline="task",
                      selector_temperature=1.0, selector_every=1),
    # per-rollout tokens: a group's G rollouts share s0 and spread over tokens; the
    # baseline is the same state's mean (leave-one-out)
    "rollout_state": dict(token_assignment="per_rollout", selector_baseline="state",
                          selector_temperature=2.0, selector_every=1),
    # + an epsilon-uniform floor on the selector's sampling
    "rollout_state_eps": dict(token_assignment="per_rollout", selector_baseline="state",
                              selector_temperature=2.0, selector_every=1,
                              selector_epsilon=0.2),
    # + a less confident warm-up (label smoothing 0.3)
    "rollout_state_smooth": dict(token_assignment="per_rollout", selector_baseline="state",
                                 selector_temperature=2.0, selector_every=1,
                                 label_smoothing=0.3),
    # + a larger REINFORCE learning rate
    "rollout_state_lr": dict(token_assignment="per_rollout", selector_baseline="state",
                             selector_temperature=2.0, selector_every=1, selector_lr=1e-2),
}

#: variants added after the first cells were recorded: they are not in the grid's recorded
#: settings (which must stay those of the finished cells); each cell records its own
#: definition under ``result["variant_settings"]``
EXTRA_VARIANTS = {
    # per-rollout tokens and the same-state baseline on the paper's schedule (update
    # every 5 steps): the per-rollout lever alone, against "paper"
    "rollout_state_every5": dict(token_assignment="per_rollout", selector_baseline="state",
                                 selector_temperature=2.0, selector_every=5),
    # smaller, repeated steps: T=1, 5 gradient steps at lr 3e-4 per update (every 5 RL
    # steps), chosen on an offline replay of the reference's outcomes
    # (benchmarks/selector_replay.py) before these cells ran
    "rollout_state_t1_ep5": dict(token_assignment="per_rollout", selector_baseline="state",
                                 selector_temperature=1.0, selector_every=5,
                                 selector_lr=3e-4, selector_epochs=5),
    # the same update on the paper's one token per group and per-task baseline: which of
    # the two levers (the update, the per-rollout tokens) carries the gain
    "paper_t1_ep5": dict(token_assignment="per_group", selector_baseline="task",
                         selector_temperature=1.0, selector_every=5, selector_lr=3e-4,
                         selector_epochs=5),
    # rollout_state_t1_ep5 with an epsilon-uniform floor: more groups hold several tokens,
    # so more of them give the same-state baseline something to compare
    "rollout_state_t1_ep5_eps0.3": dict(token_assignment="per_rollout",
                                        selector_baseline="state", selector_temperature=1.0,
                                        selector_every=5, selector_lr=3e-4, selector_epochs=5,
                                        selector_epsilon=0.3),
    # rollout_state_t1_ep5 with an entropy bonus instead of the floor (the entropy
    # lever; the best of the offline replay's variants, run after the three above)
    "rollout_state_t1_ep5_entropy": dict(token_assignment="per_rollout",
                                         selector_baseline="state", selector_temperature=1.0,
                                         selector_every=5, selector_lr=3e-4,
                                         selector_epochs=5, selector_entropy_coef=0.05),
}

SCALES = {
    "small": dict(suite="spatial", tasks=None, budget=256, steps=20, seeds=[0, 1, 2],
                  eval_every=5, eval_init_states=50, sampled_rollouts=8),
}


def make_grid(scale: str = "small", variants=None, seeds=None) -> Grid:
    """The variant x seed grid (``variants``: a subset, in this order; default: VARIANTS;
    ``seeds``: default the scale's)."""
    s = SCALES[scale]
    settings = {k: v for k, v in s.items() if k != "seeds"}
    names = list(VARIANTS) if variants is None else list(variants)
    unknown = [v for v in names if v not in VARIANTS and v not in EXTRA_VARIANTS]
    if unknown:
        raise ValueError(f"Unknown variant(s) {unknown}; expected some of "
                         f"{[*VARIANTS, *EXTRA_VARIANTS]}.")
    seeds = s["seeds"] if seeds is None else [int(x) for x in seeds]
    return Grid(BENCHMARK, {"variant": names, "seed": seeds},
                {**settings, "grpo": RECIPE_GRPO, "variants": VARIANTS})


def load_start(progress: bool = False):
    """The recipe's RL start (K=3, 12,000 SFT steps, seed 0), cached under START_PATH."""
    return prepare_rl("spatial", path=START_PATH, progress=progress)


def make_cell_fn(progress: bool):
    """One ``selector_only`` run of a variant with one RL seed."""
    starts = {}

    def run(cell) -> dict:
        if "start" not in starts:
            starts["start"] = load_start(progress)
        start = starts["start"]
        s, p = cell.settings, cell.params
        definition = {**VARIANTS, **EXTRA_VARIANTS}[p["variant"]]
        variant = dict(definition)
        smoothing = variant.pop("label_smoothing", 0.0)
        selector = copy.deepcopy(start.selector)
        warmup = None
        if smoothing:
            selector, res = make_selector(start.demos, start.book, seed=0,
                                          label_smoothing=smoothing)
            warmup = {"held_out_accuracy": res.held_out_accuracy,
                      "train_accuracy": res.train_accuracy}
        grpo = {**s["grpo"], **variant}
        config = GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["steps"],
                            rollouts_per_step=s["budget"], eval_every=s["eval_every"],
                            eval_init_states=s["eval_init_states"], seed=cell.seed,
                            tokens="selector", update_policy=False, out=str(cell.scratch),
                            progress=progress, collector="single", **grpo)
        actor = copy.deepcopy(start.warmup.policies["extoken"])
        before = {k: v.clone() for k, v in actor.state_dict().items()}
        result = train_grpo(config, actor, selector=selector)
        frozen = all(torch.equal(before[k], v) for k, v in actor.state_dict().items())
        keys = ("train/success", "train/token_entropy", "train/groups_kept",
                "selector/mean_reward", "selector/entropy", "selector/mean_advantage",
                "selector/num_records")
        return {
            "evals": [{"step": e["step"], "success": e["success"], "tokens": e["tokens"]}
                      for e in result.evals],
            "history": [{k: h.get(k) for k in ("step", *keys)} for h in result.history],
            "policy_bit_identical": frozen,
            "variant_settings": definition,
            "selector_warmup": warmup or {
                "held_out_accuracy": start.selector_warmup.held_out_accuracy,
                "train_accuracy": start.selector_warmup.train_accuracy},
            "config": config_record(config) | {"out": None},
            "wall_time": result.wall_time,
        }

    return run


def run_reference(out: Path, scale: str = "small", progress: bool = False) -> dict:
    """Greedy and sampled success of every token on every eval layout (resumable per part)."""
    s = SCALES[scale]
    path = out / "reference.json"
    parts_dir = out / "reference_parts"
    parts_dir.mkdir(parents=True, exist_ok=True)
    start = load_start(progress)
    actor = copy.deepcopy(start.warmup.policies["extoken"])
    g = RECIPE_GRPO
    actor.set_distribution(temperature=1.0, sampling=g["sampling"], noise_std=g["noise_std"])
    K = start.book.K
    common = dict(split="eval", n_init_states=s["eval_init_states"], tasks=s["tasks"],
                  progress=progress)

    def part(name, **kw):
        f = parts_dir / f"{name}.json"
        if f.exists():
            return torch.tensor(json.loads(f.read_text()))
        res = evaluate(actor, s["suite"], **common, **kw)
        atomic_write_json(f, res.success.int().tolist())
        print(f"reference part {name}: success {res.mean:.3f}", flush=True)
        return res.success.int()

    previous = actor.decoding
    actor.set_distribution(decoding=g["eval_decoding"])
    greedy = torch.stack([part(f"greedy_k{k}", tokens=k, deterministic=True) for k in range(K)])
    actor.set_distribution(decoding=previous)
    sampled = torch.stack([torch.stack([
        part(f"sampled_k{k}_r{r}", tokens=k, deterministic=False, seed=1000 + r)
        for k in range(K)]) for r in range(s["sampled_rollouts"])])
    base = copy.deepcopy(start.warmup.policies["baseline"])
    base.set_distribution(decoding=g["eval_decoding"])
    f = parts_dir / "greedy_baseline.json"
    if f.exists():
        baseline = torch.tensor(json.loads(f.read_text()))
    else:
        baseline = evaluate(base, s["suite"], tokens=None, deterministic=True, **common
                            ).success.int()
        atomic_write_json(f, baseline.tolist())
    record = {"greedy": greedy.tolist(),            # [K, tasks, init]
              "sampled": sampled.tolist(),          # [R, K, tasks, init]
              "baseline_greedy": baseline.tolist(),  # [tasks, init]
              "K": K, "sampled_rollouts": s["sampled_rollouts"],
              "rollout_distribution": {"sampling": g["sampling"], "noise_std": g["noise_std"]},
              "summary": reachable_summary(greedy, sampled)}
    atomic_write_json(path, record)
    return record


def reachable_summary(greedy: torch.Tensor, sampled: torch.Tensor) -> dict:
    """What token choice can give: E[max_k p_k] (naive and held-out), per task, greedy.

    Args:
        greedy: ``[K, tasks, init]`` greedy success.
        sampled: ``[R, K, tasks, init]`` sampled success (R rollouts per layout and token).
    """
    p = sampled.float().mean(0)  # [K, T, I]
    R = sampled.shape[0]
    a, b = sampled[: R // 2].float().mean(0), sampled[R // 2:].float().mean(0)
    # choose on one half, score on the other (both ways): no max over the scored noise
    pick_a, pick_b = a.argmax(0, keepdim=True), b.argmax(0, keepdim=True)
    held = 0.5 * (b.gather(0, pick_a).mean() + a.gather(0, pick_b).mean())
    per_task_best = p.mean(-1).max(0).values.mean()  # one token per task, chosen in-sample
    return {
        "reachable_naive": float(p.max(0).values.mean()),
        "reachable_held_out": float(held),
        "best_token_per_task": float(per_task_best),
        "uniform_token": float(p.mean()),
        "greedy_oracle": float(greedy.float().max(0).values.mean()),
        "greedy_uniform": float(greedy.float().mean()),
        "note": "a max over noisy estimates is biased upward; reachable_held_out chooses "
                "the token on half the rollouts and scores it on the other half",
    }


def selector_value(tokens, table: torch.Tensor) -> float:
    """``table[token(s), s]`` averaged over layouts; ``tokens`` ``[tasks, init]``."""
    t = torch.as_tensor(tokens).long().unsqueeze(0)
    return float(table.float().gather(0, t).mean())


def run_following(out: Path, scale: str = "small", progress: bool = False,
                  init_states: int = 20, seed: int = 0) -> dict:
    """Token following before and after ``extoken`` RL, per token assignment (resumable)."""
    from torchrl_extoken.evaluation import evaluate_tokens, token_following

    s = SCALES[scale]
    path = out / "following.json"
    record = json.loads(path.read_text()) if path.exists() else {}
    start = load_start(progress)
    g = RECIPE_GRPO

    def following(actor):
        actor.set_distribution(decoding=g["eval_decoding"])
        sweep = evaluate_tokens(actor, s["suite"], split="eval", n_init_states=init_states,
                                record_paths=True, progress=progress)
        f = token_following(sweep, start.book, start.demos)
        return {"following": f.following, "n_counted": f.n_counted,
                "success_per_token": sweep.success.float().mean((1, 2)).tolist()}

    if "before" not in record:
        record["before"] = following(copy.deepcopy(start.warmup.policies["extoken"]))
        atomic_write_json(path, record)
    # per token assignment with the schedules of the first cells, then the recipe's
    # selector training (RECIPE_SELECTOR: per-rollout tokens and its own update)
    runs = {"per_group": VARIANTS["paper"], "per_rollout": VARIANTS["rollout_state"],
            "recipe": {**RECIPE_SELECTOR, "selector_every": g["selector_every"]}}
    for assignment, variant in runs.items():
        if assignment in record:
            continue
        config = GRPOConfig(suite=s["suite"], tasks=s["tasks"], steps=s["steps"],
                            rollouts_per_step=s["budget"], eval_every=0, eval_init_states=5,
                            seed=seed, tokens="selector", progress=progress,
                            collector="single", out=str(out / "scratch" / f"following_{assignment}"),
                            **{**g, **variant})
        actor = copy.deepcopy(start.warmup.policies["extoken"])
        result = train_grpo(config, actor, selector=copy.deepcopy(start.selector))
        record[assignment] = {**following(actor), "variant": variant,
                              "train_success": [h["train/success"] for h in result.history],
                              "groups_kept": [h["train/groups_kept"] for h in result.history]}
        atomic_write_json(path, record)
        print(f"following after {assignment}: {record[assignment]['following']:.3f}", flush=True)
    return record


def main(argv=None):
    return grid_main(
        BENCHMARK,
        lambda args: make_grid(args.scale, None if args.variants is None else args.variants.split(","),
                               None if args.seeds is None else args.seeds.split(",")),
        lambda out, progress: make_cell_fn(progress), argv,
        description=__doc__.split("\n\n")[0], add_arguments=_add_arguments,
        before_cells=_other_modes)


def _add_arguments(parser) -> None:
    parser.add_argument("--reference", action="store_true",
                        help="measure the frozen policy's per-token success table only")
    parser.add_argument("--variants", default=None,
                        help="comma-separated variants to run (default: every one of VARIANTS)")
    parser.add_argument("--seeds", default=None,
                        help="comma-separated RL seeds (default: the scale's, 0,1,2)")
    parser.add_argument("--following", action="store_true",
                        help="token following before and after extoken RL, per assignment")


def _other_modes(args, parser):
    """Runs ``--reference`` or ``--following`` instead of the cells; a scale this benchmark
    does not define runs as ``small``."""
    if args.scale not in SCALES:
        args.scale = "small"
    if args.reference:
        return run_reference(cell_out(BENCHMARK, args), args.scale, args.progress)
    if args.following:
        return run_following(cell_out(BENCHMARK, args), args.scale, args.progress)
    return None


if __name__ == "__main__":
    main()
