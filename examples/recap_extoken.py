"""RECAP with exploration tokens on the embedded suite: advantage-conditioned SFT, iterated.

    python examples/recap_extoken.py                      # spatial, 2 modes x 6 iterations
    python examples/recap_extoken.py --modes recap_tokens --iterations 12 --budget 128

Stages, top to bottom:

1. the recipe's start (``prepare_rl``: demos, K=3 tokens, the token-conditioned warm-up
   and the no-token baseline, the selector), cached under ``--start``;
2. per ``--modes`` entry, RECAP from a copy of the warm-up policy with the advantage
   indicator added (``with_advantage_input``, which acts as the warm-up did until trained):
   ``recap`` (no tokens) or ``recap_tokens`` (each rollout carries its selector token,
   the selector trained by REINFORCE each iteration);
3. evaluation on the eval init states, greedy: the warm-up, then the RECAP policy at
   ``I = 1`` (deployment), unconditioned (``I`` dropped) and at ``I = 0``: the indicator
   should order them.

Writes ``<out>/summary.json`` and ``<out>/summary.png`` (eval success over iterations).
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_extoken.analysis import success_ci  # noqa: E402
from torchrl_extoken.recipes import (  # noqa: E402
    parse_args_into,
    prepare_rl,
    run_config,
    write_results,
)
from torchrl_extoken.training import (  # noqa: E402
    RecapConfig,
    evaluate_run,
    format_config,
    train_recap,
)

MODE_TOKENS = {"recap": None, "recap_tokens": "selector"}


@dataclasses.dataclass
class Args:
    suite: str = "spatial"
    """the embedded suite"""
    tasks: str = "all"
    """comma-separated task ids, or all"""
    modes: str = "recap,recap_tokens"
    """comma-separated: recap (no tokens), recap_tokens (the selector's tokens)"""
    iterations: int = 6
    """RECAP iterations"""
    budget: int = 128
    """episodes collected per iteration (groups of 8 from one init state)"""
    sft_steps: int = 400
    """SFT steps per iteration"""
    demos_per_task: int = 50
    """expert demos per task for the warm-up"""
    warmup_steps: int = 12000
    """the warm-up's SFT steps (the recipe's)"""
    eval_init_states: int = 20
    """eval init states per task"""
    seed: int = 0
    """seeds everything"""
    start: str = "runs/start"
    """cache folder of the recipe's start"""
    out: str = "runs/recap_extoken"
    """output folder"""


def main() -> None:
    args, progress = parse_args_into(Args, description=__doc__.split("\n\n")[0], progress_flag=True)
    torch.set_num_threads(1)
    tasks = None if args.tasks == "all" else [int(t) for t in args.tasks.split(",")]
    out = Path(args.out)

    # 1. the recipe's start: demos, tokens, both warm-up policies, the selector
    start = prepare_rl(args.suite, tasks=tasks, demos_per_task=args.demos_per_task,
                       warmup_steps=args.warmup_steps, seed=args.seed, path=args.start,
                       progress=progress)

    summary = {"args": dataclasses.asdict(args), "modes": {}}
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for mode in args.modes.split(","):
        tokens = MODE_TOKENS[mode]
        # 2. RECAP from a copy of the warm-up policy, with the indicator input added
        warm = start.warmup.policies["baseline" if tokens is None else "extoken"]
        actor = warm.with_advantage_input()
        selector = copy.deepcopy(start.selector) if tokens else None
        config = run_config(None, ["grpo"], cls=RecapConfig, suite=args.suite, tasks=tasks,
                            tokens=tokens, steps=args.iterations, rollouts_per_step=args.budget,
                            sft_steps=args.sft_steps, eval_init_states=args.eval_init_states,
                            eval_every=1, seed=args.seed, out=str(out / mode),
                            progress=progress)
        print(f"\n## RECAP config ({mode})\n" + format_config(config))
        result = train_recap(config, actor, selector, demos=start.demos,
                             demo_tokens=start.book)

        # 3. greedy evaluation on the eval init states: I = 1, dropped, I = 0
        rows = {}
        for name, fixed in (("I=1 (deployed)", 1), ("unconditioned", None), ("I=0", 0)):
            actor.set_advantage(fixed)
            row = evaluate_run(actor, config, selector=selector, episodes=True)
            rows[name] = row
        actor.set_advantage(1)
        ci = {k: success_ci(sum(row["episodes"]["success"], [])) for k, row in rows.items()}
        summary["modes"][mode] = {
            "curve": result.eval_curve(),
            "eval": {k: {"success": c.mean, "ci": [c.lo, c.hi]} for k, c in ci.items()},
            "warm_up_success": result.evals[0]["success"],
            "wall_time": result.wall_time,
        }
        print(f"## {mode}: warm-up {result.evals[0]['success']:.3f}; after "
              f"{args.iterations} iterations: " + ", ".join(
                  f"{k} {c.mean:.3f} [{c.lo:.3f}, {c.hi:.3f}]" for k, c in ci.items()),
              flush=True)
        curve = result.eval_curve()
        ax.plot(curve["interactions"], curve["success"], marker="o", label=mode)
    ax.set(xlabel="env steps collected", ylabel="eval success (greedy, I = 1)")
    ax.legend()
    fig.tight_layout()
    write_results(out, "summary", summary, figure=fig)


if __name__ == "__main__":
    main()
