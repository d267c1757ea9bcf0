"""How to decode a binned chunk policy: per-bin argmax, expected value, or sampling.

Builds (or resumes) the recipe's warm-up policy (``make_warmup(demos_used="all")``, the
starting point of ``benchmarks/grpo_learning.py``) and evaluates it on the eval init
states with each decoding: ``argmax`` and ``mean`` greedy actions, and sampling at
temperatures 1.0, 0.5 and 0.3. Writes ``<out>/decoding.json`` and ``<out>/decoding.md``.

Usage::

    python benchmarks/decoding.py --out results/grpo_learning   # reuses its warm-up
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.recipes import make_book, make_demos, make_warmup, write_results
from torchrl_extoken.recipes.reporting import command_line, versions

DECODINGS = [("argmax", "argmax", 1.0, True), ("mean", "mean", 1.0, True),
             ("sample T=1.0", "argmax", 1.0, False), ("sample T=0.5", "argmax", 0.5, False),
             ("sample T=0.3", "argmax", 0.3, False)]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument("--warmup-steps", type=int, default=6000)
    parser.add_argument("--eval-init-states", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/grpo_learning")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    demos = make_demos(args.suite, args.demos_per_task, seed=args.seed, path=out / "demos")
    book = make_book(demos, seed=args.seed)
    run = make_warmup(demos, book, steps=args.warmup_steps, seed=args.seed,
                      instruction="task_id", demos_used="all", baseline=True,
                      token_policy=False, checkpoint_dir=out / "warmup")
    actor = run.policies["baseline"]
    rows = []
    for name, decoding, temperature, greedy in DECODINGS:
        actor.set_distribution(decoding=decoding, temperature=temperature)
        res = evaluate(actor, args.suite, tokens=None, n_init_states=args.eval_init_states,
                       deterministic=greedy, seed=args.seed, progress=False)
        rows.append({"decoding": name, "success": res.mean, "episodes": int(res.success.numel())})
        print(rows[-1], flush=True)
    table = ["| decoding | eval success | episodes |", "|---|---|---|"]
    table += [f"| {r['decoding']} | {r['success']:.3f} | {r['episodes']} |" for r in rows]
    payload = {"suite": args.suite, "warmup_steps": args.warmup_steps, "rows": rows,
               "versions": versions(), "command": command_line(argv)}
    write_results(out, "decoding", payload, table="\n".join(table) + "\n")
    return payload


if __name__ == "__main__":
    main()
