"""GRPO learning curve from the recipe's warm-up: greedy eval success before and after.

1. expert demos on the train init states, tokens, and a base SFT on every demo
   (``recipes.make_warmup(demos_used="all")``, expected-value decoding);
2. :func:`~torchrl_extoken.training.train_grpo` from that policy, evaluating greedily
   on the disjoint eval init states every ``--eval-every`` steps;
3. a final greedy evaluation on every eval init state (50 per task) before and after.

Writes ``<out>/result.json`` (the config, the per-step log, the evaluations, interactions
and wall times) and ``<out>/learning_curve.png``. Cells are resumable: the warm-up and
GRPO both checkpoint into ``<out>``, and a rerun continues where a cut run stopped.

Usage::

    python benchmarks/grpo_learning.py --suite spatial --steps 80 --out results/grpo_learning
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_extoken.evaluation import evaluate  # noqa: E402
from torchrl_extoken.recipes import make_book, make_demos, make_warmup  # noqa: E402
from torchrl_extoken.recipes.cli import add_field_arguments  # noqa: E402
from torchrl_extoken.recipes.reporting import command_line, versions  # noqa: E402
from torchrl_extoken.training import GRPOConfig, train_grpo  # noqa: E402
from torchrl_extoken.utils import atomic_write, atomic_write_json  # noqa: E402

#: GRPOConfig fields this benchmark sets itself, or that the command line cannot give
SET_HERE = ("suite", "tokens", "out", "selector", "token_mask")


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's own flags, and one per GRPOConfig field (typed by its annotation)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument("--warmup-steps", type=int, default=6000)
    parser.add_argument("--mode", default="grpo", choices=["grpo", "uniform"])
    parser.add_argument("--final-eval-states", type=int, default=50)
    parser.add_argument("--out", default="results/grpo_learning")
    # the selector section is left out: the modes run here draw no selector token; a flag
    # not given leaves the benchmark's own default below
    add_field_arguments(parser, GRPOConfig, skip=SET_HERE, defaults=False)
    return parser


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(GRPOConfig)
                 if f.name not in SET_HERE and hasattr(args, f.name)}
    config = GRPOConfig(**{**dict(suite=args.suite, tokens=None if args.mode == "grpo"
                                  else "uniform", out=str(out / "grpo"), eval_decoding="mean",
                                  lr=1e-4, epochs=4, minibatch_size=256), **overrides})
    t0 = time.perf_counter()
    demos = make_demos(args.suite, args.demos_per_task, seed=config.seed, path=out / "demos",
                       progress=config.progress)
    book = make_book(demos, seed=config.seed)
    run = make_warmup(demos, book, steps=args.warmup_steps, seed=config.seed,
                      instruction="task_id", demos_used="all", decoding="mean",
                      baseline=args.mode == "grpo", token_policy=args.mode != "grpo",
                      checkpoint_dir=out / "warmup",
                      progress=config.progress)
    actor = run.policies["baseline" if args.mode == "grpo" else "extoken"]
    warmup_s = time.perf_counter() - t0

    def final_eval():
        actor.set_distribution(decoding="mean")
        return evaluate(actor, args.suite, tokens=config.tokens,
                        n_init_states=args.final_eval_states, seed=config.seed,
                        progress=False)

    before = final_eval()
    result = train_grpo(config, actor)
    after = final_eval()
    payload = {
        "suite": args.suite, "mode": args.mode, "warmup_steps": args.warmup_steps,
        "eval_success_before": before.mean, "eval_success_after": after.mean,
        "eval_per_task_before": before.per_task(), "eval_per_task_after": after.per_task(),
        "final_eval_episodes": int(before.success.numel()),
        "interactions": result.history[-1]["charts/interactions"],
        "wall_s": {"warmup": warmup_s, **result.wall_time},
        "grpo": result.to_dict(), "versions": versions(), "command": command_line(argv),
    }
    atomic_write_json(out / "result.json", json.loads(json.dumps(payload, default=str)))
    plot(payload, out / "learning_curve.png")
    print(f"greedy eval success {before.mean:.3f} -> {after.mean:.3f} over "
          f"{payload['interactions']:,} env steps; GRPO wall {sum(result.wall_time.values()):.0f}s")
    return payload


def plot(payload: dict, path: Path) -> None:
    """Greedy eval success and sampled train success against env interactions."""
    hist, evals = payload["grpo"]["history"], payload["grpo"]["evals"]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot([h["charts/interactions"] for h in hist], [h["train/success"] for h in hist],
            alpha=0.5, label="train success (sampled, train init states)")
    ax.plot([e["interactions"] for e in evals], [e["success"] for e in evals], "o-",
            label="eval success (greedy, eval init states)")
    ax.set(xlabel="env interactions", ylabel="success rate", ylim=(0, 1),
           title=f"GRPO on {payload['suite']} ({payload['mode']})")
    ax.legend()
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


if __name__ == "__main__":
    main()
