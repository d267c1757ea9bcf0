"""Does the token selector pick good tokens, and does its pick follow the layout?

From the recipe's warm-up (``recipes.prepare_rl``; pass the ``--shared`` folder of a
benchmark to reuse its cached warm-up), the token-conditioned policy is evaluated
greedily on the eval init states with:

* ``selector``: the warmed-up selector's argmax token per episode (initial observation);
* ``uniform``: a uniform random token per episode;
* ``argmax-mode``: the best fixed token per task (measured on the *train* init states);
* ``oracle``: the best of the K fixed tokens per episode (an upper bound);
* ``baseline``: the ``use_token=False`` policy on the same demos.

Token following of this warm-up
(:func:`~torchrl_extoken.evaluation.token_following` over the fixed-token sweep).

Token feasibility: how often each pick is a token whose mode is feasible on the
layout (:func:`~torchrl_extoken.evaluation.feasible_tokens`; a token to a blocked mode
asks for a behaviour no demo showed from such a state), and the sweep's success on
feasible against blocked tokens.

Layout dependence: per task, how many distinct tokens the selector chooses across the
eval layouts, and how often its choice is one of the tokens that succeed on that
layout (``hit rate``, only counting layouts where some token succeeds) against the
same rate for a uniform pick. Writes ``<out>/selector_eval.{json,md}``.

Usage::

    python benchmarks/selector_eval.py --tasks 0 2 5 9 --shared results/sample_efficiency/small/shared
    # the warm-up with every mode per init state and fallback tokens:
    python benchmarks/selector_eval.py --tasks 0 2 5 9 --demo-modes all --blocked-tokens fallback \
        --out results/selector_eval_fallback
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchrl_extoken.evaluation import (
    evaluate,
    evaluate_tokens,
    feasible_tokens,
    token_following,
)
from torchrl_extoken.recipes import argmax_mode_tokens, prepare_rl, write_results
from torchrl_extoken.recipes.reporting import command_line, versions


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--tasks", type=int, nargs="*", default=None)
    parser.add_argument("--K", type=int, default=6)
    parser.add_argument("--warmup-steps", type=int, default=3000)
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument("--eval-init-states", type=int, default=20)
    parser.add_argument("--shared", default=None, help="warm-up cache folder")
    parser.add_argument("--demo-modes", choices=["sample", "all"], default="sample",
                        help="demos: one mode per init state, or every feasible mode")
    parser.add_argument("--blocked-tokens", choices=["none", "fallback"], default="none",
                        help="warm-up: also train tokens to undemonstrated modes (fallback)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/selector_eval")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = prepare_rl(args.suite, tasks=args.tasks, demos_per_task=args.demos_per_task,
                       K=args.K, warmup_steps=args.warmup_steps, seed=0,
                       path=args.shared or Path(args.out) / "shared",
                       demo_modes=args.demo_modes, blocked_tokens=args.blocked_tokens)
    actor, baseline = start.warmup.policies["extoken"], start.warmup.policies["baseline"]
    ev = dict(tasks=args.tasks, n_init_states=args.eval_init_states, seed=args.seed,
              progress=False)
    rows = {}
    rows["selector"] = evaluate(actor, args.suite, tokens=start.selector, **ev)
    rows["uniform"] = evaluate(actor, args.suite, tokens="uniform", **ev)
    _, best_per_task = argmax_mode_tokens(actor, args.suite, n_init_states=10,
                                          tasks=args.tasks, seed=args.seed, progress=False)
    rows["argmax-mode"] = evaluate(actor, args.suite, tokens=best_per_task, **ev)
    rows["baseline"] = evaluate(baseline, args.suite, tokens=None, **ev)
    sweep = evaluate_tokens(actor, args.suite, record_paths=True, **ev)
    following = {"feasible_tokens": token_following(sweep, start.book, start.demos).following,
                 "all_tokens": token_following(sweep, start.book, start.demos,
                                               tokens="all").following,
                 "successful_episodes": token_following(sweep, start.book, start.demos,
                                                        episodes="success").following}
    wins = torch.stack([r.success for r in sweep.results], -1)  # [tasks, init, K]
    oracle = wins.any(-1).float()

    chosen = rows["selector"].tokens  # [tasks, init]
    solvable = wins.any(-1)
    hit = wins.gather(-1, chosen.unsqueeze(-1)).squeeze(-1)
    per_task = []
    for r, name in enumerate(rows["selector"].task_names):
        m = solvable[r]
        per_task.append({
            "task": name,
            "distinct_tokens_chosen": int(chosen[r].unique().numel()),
            "distinct_best_tokens": int(wins[r][m].float().argmax(-1).unique().numel())
            if m.any() else 0,
            "selector_hit_rate": float(hit[r][m].float().mean()) if m.any() else None,
            "uniform_hit_rate": float(wins[r][m].float().mean()) if m.any() else None,
        })
    summary = {name: res.mean for name, res in rows.items()}
    summary["oracle"] = float(oracle.mean())
    ok = feasible_tokens(start.book, start.demos, args.suite, rows["selector"].task_ids,
                         n_init_states=args.eval_init_states)[..., : wins.shape[-1]]
    feasibility = {
        "uniform_pick_feasible": float(ok.float().mean()),
        "selector_pick_feasible": float(ok.gather(-1, chosen.unsqueeze(-1)).float().mean()),
        "success_feasible_tokens": float(wins[ok].float().mean()) if ok.any() else None,
        "success_blocked_tokens": float(wins[~ok].float().mean()) if (~ok).any() else None,
    }
    m = solvable
    payload = {
        "suite": args.suite, "tasks": rows["selector"].task_names, "K": args.K,
        "success": summary, "episodes": int(chosen.numel()),
        "selector_hit_rate": float(hit[m].float().mean()) if m.any() else None,
        "uniform_hit_rate": float(wins[m].float().mean()) if m.any() else None,
        "per_task": per_task,
        "feasibility": feasibility,
        "following": following,
        "selector_warmup": {"train_accuracy": start.selector_warmup.train_accuracy,
                            "held_out_accuracy": start.selector_warmup.held_out_accuracy,
                            "chance": start.selector_warmup.chance},
        "selector_tokens": chosen.tolist(), "versions": versions(),
        "command": command_line(argv),
    }
    table = ["| tokens | eval success |", "|---|---|"]
    table += [f"| {k} | {v:.3f} |" for k, v in summary.items()]
    table += ["", "| task | distinct tokens chosen | distinct best tokens | selector hit rate "
              "| uniform hit rate |", "|---|---|---|---|---|"]

    def fmt(v):
        return "n/a" if v is None else f"{v:.2f}"

    table += [f"| {t['task']} | {t['distinct_tokens_chosen']} | {t['distinct_best_tokens']} | "
              f"{fmt(t['selector_hit_rate'])} | {fmt(t['uniform_hit_rate'])} |" for t in per_task]
    table += ["", f"{payload['episodes']} eval episodes per row (greedy, mean decoding); "
              f"hit rate over layouts where some token succeeds: selector "
              f"{fmt(payload['selector_hit_rate'])}, uniform {fmt(payload['uniform_hit_rate'])}.",
              "", "Token feasibility (the token's mode is feasible on the layout): "
              f"{fmt(feasibility['uniform_pick_feasible'])} of uniform picks, "
              f"{fmt(feasibility['selector_pick_feasible'])} of the selector's; sweep success "
              f"{fmt(feasibility['success_feasible_tokens'])} on feasible tokens against "
              f"{fmt(feasibility['success_blocked_tokens'])} on blocked ones.",
              "", "Token following of this warm-up (evaluation.token_following, the sweep): "
              f"{fmt(following['feasible_tokens'])} (tokens whose mode is feasible), "
              f"{fmt(following['all_tokens'])} (every token), "
              f"{fmt(following['successful_episodes'])} (successful episodes)."]
    write_results(Path(args.out), "selector_eval", payload, table="\n".join(table) + "\n")
    print("\n".join(table))
    return payload


if __name__ == "__main__":
    main()
