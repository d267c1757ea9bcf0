"""How to decode a binned chunk policy: per-bin argmax, expected value, or sampling.

Builds (or resumes) the recipe's warm-up policy (``make_warmup(demos_used="all")``, the
starting point of ``benchmarks/grpo_learning.py``) and evaluates it on the eval init
states with each decoding: ``argmax`` and ``mean`` greedy actions, sampling the bins at
temperatures 1.0, 0.5 and 0.3, and Gaussian sampling around the ``mean`` action
(``sampling="gaussian"``) at noise std 0.05, 0.1 and 0.2. Writes ``<out>/decoding.json`` and ``<out>/decoding.md``.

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

# (name, actor.set_distribution kwargs, greedy?)
DECODINGS = [("argmax", dict(decoding="argmax"), True),
             ("mean", dict(decoding="mean"), True),
             *[(f"sample bins T={t}", dict(sampling="bins", temperature=t), False)
               for t in (1.0, 0.5, 0.3)],
             *[(f"sample gaussian std={s}", dict(sampling="gaussian", temperature=1.0,
                                                  noise_std=s), False)
               for s in (0.05, 0.1, 0.2)]]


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
    for name, settings, greedy in DECODINGS:
        actor.set_distribution(**settings)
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
