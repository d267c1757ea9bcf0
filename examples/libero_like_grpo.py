"""ExToken on the embedded LIBERO-like suite: demos, tokens, warm-up, GRPO, evaluation.

    python examples/libero_like_grpo.py                    # small default: spatial, ~10 min
    python examples/libero_like_grpo.py --modes grpo --rl-steps 40 --budget 128

Stages, top to bottom (each prints a table; everything lands in ``--out`` as JSON/PNG):

1. expert demos from the scripted multimodal experts (train init states only);
2. exploration tokens: per-task K-means over task-frame trajectory embeddings, with
   their NMI against the experts' true modes;
3. warm-up SFT on every demo, each paired with its cluster's token, and the
   unconditioned baseline on the very same demos;
   The token selector is warmed up on (each demo's initial observation -> its token);
4. GRPO from copies of the warm-up policies, for each ``--modes`` entry: ``grpo`` (no
   token, the baseline), ``uniform`` (ExToken's structured exploration: a uniform token
   per GRPO group, held fixed for the episode) and ``extoken`` (the selector's token per
   group, the selector trained by REINFORCE on the groups' mean successes);
5. greedy evaluation on the disjoint eval init states, after warm-up and after RL
   (``extoken``: the selector's argmax token), plus the selector's choice per layout.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_extoken.envs import format_success_table, get_suite  # noqa: E402
from torchrl_extoken.evaluation import evaluate  # noqa: E402
from torchrl_extoken.recipes import (  # noqa: E402
    RECIPE_SELECTOR,
    RECIPE_WARMUP_STEPS,
    make_book,
    make_demos,
    make_selector,
    make_warmup,
    mode_policy,
    parse_args_into,
    run_config,
    run_mode,
    write_results,
)
from torchrl_extoken.tokens import cluster_quality, format_quality_table  # noqa: E402
from torchrl_extoken.training import format_config  # noqa: E402


@dataclasses.dataclass
class Args:
    suite: str = "spatial"
    """suite of the embedded benchmark: spatial, object, goal or long"""
    seed: int = 0
    demos_per_task: int = 50
    """expert demos per task (LIBERO ships 50)"""
    num_tokens: int = 3
    """K, exploration tokens per task (the recipe's K=3: one per behaviour mode of this
    suite; the paper's K=6 splits each mode in two here, which costs skill)"""
    chunk_size: int = 8
    """H, env steps per policy decision"""
    warmup_steps: int = 3000
    """SFT steps per policy (batch 128, lr 3e-4). The flagship's time budget keeps 3,000;
    the recipe's RL start (benchmarks, prepare_rl) trains to convergence, 12,000"""
    modes: str = "grpo,uniform,extoken"
    """comma-separated RL modes: grpo (no token), uniform (uniform token per group),
    extoken (the selector's token per group, trained by REINFORCE)"""
    selector_warmup_steps: int = 300
    """cross-entropy steps of the token selector on the demos' tokens"""
    budget: int = 64
    """B, rollouts per RL step (groups of 8)"""
    rl_steps: int = 10
    """GRPO steps per mode"""
    lr: float = 3e-5
    """GRPO learning rate"""
    noise_std: float = 0.1
    """std of the Gaussian rollout noise around the policy's mean action"""
    token_assignment: str = RECIPE_SELECTOR["token_assignment"]
    """per_rollout (the recipe's: a group's rollouts compare tokens at the same state) or
    per_group (the paper's)"""
    eval_init_states: int = 20
    """eval init states per task (the eval split holds 50, disjoint from train)"""
    periodic_eval_init_states: int = 5
    """eval init states per task of the evaluations during GRPO (the curves; the first
    ones of the eval split, a subset of the table's)"""
    out: str = "runs/libero_like_grpo"


def main() -> None:
    args, progress = parse_args_into(Args, description=__doc__.split("\n\n")[0], progress_flag=True)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suite = get_suite(args.suite)
    report: dict = {"args": dataclasses.asdict(args), "tasks": suite.task_names, "seconds": {}}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        report["seconds"][stage] = round(time.perf_counter() - clock, 1)
        clock = time.perf_counter()

    # 1. expert demos ------------------------------------------------------------------
    demos = make_demos(args.suite, args.demos_per_task, seed=args.seed, path=out / "demos",
                       progress=progress)
    print("\n## expert demos (train init states)\n" + format_success_table(demos))
    report["expert_success"] = float(demos.td["success"].float().mean())
    lap("demos")

    # 2. exploration tokens (task-frame encoder: embeddings capture behaviour, not layout)
    book = make_book(demos, args.num_tokens, seed=args.seed, path=out / "token_book.pt")
    quality = cluster_quality(book, demos)
    print("\n## token quality vs the experts' true modes\n" + format_quality_table(quality))
    report["token_quality"] = quality
    lap("tokens")

    # 3. warm-up SFT on every demo with its token, and the baseline on the same demos.
    # The greedy action is the bins' expected value: per-bin argmax of a 256-bin head
    # decodes far worse (see docs/FINDINGS.md, GRPO settings).
    run = make_warmup(demos, book, chunk_size=args.chunk_size, steps=args.warmup_steps,
                      seed=args.seed, instruction="task_id", demos_used="all",
                      decoding="mean", checkpoint_dir=out, progress=progress)
    print(f"\n## warm-up on {len(run.data)} chunk samples of every demo")
    if args.warmup_steps < RECIPE_WARMUP_STEPS:
        print(f"note: {args.warmup_steps:,} SFT steps, for the flagship's time budget; the "
              f"recipe's RL start trains {RECIPE_WARMUP_STEPS:,} (converged), which follows "
              "tokens better and starts RL stronger (--warmup-steps to change)")
    report["warmup_history"] = run.histories
    # the selector learns which token the demos used from each initial observation
    selector, selector_warmup = make_selector(demos, book, steps=args.selector_warmup_steps,
                                              seed=args.seed)
    print(f"selector warm-up: {selector_warmup.summary()}")
    report["selector_warmup"] = {"train_accuracy": selector_warmup.train_accuracy,
                                 "held_out_accuracy": selector_warmup.held_out_accuracy,
                                 "chance": selector_warmup.chance}
    lap("warmup")

    # 4./5. GRPO per mode, from copies of the same warm-up, evaluated greedily on the
    # eval init states before and after (extoken: the selector's argmax token)
    modes = args.modes.split(",")
    results, evals, chosen = {}, {}, {}
    for mode in modes:
        # the recipe's selector training (RECIPE_SELECTOR) with the chosen token assignment:
        # the same-state baseline needs one token per rollout, one per group the per-task one
        config = run_config(mode, ["selector"], suite=args.suite, steps=args.rl_steps,
                            rollouts_per_step=args.budget, lr=args.lr, sampling="gaussian",
                            noise_std=args.noise_std, token_assignment=args.token_assignment,
                            selector_baseline="state" if args.token_assignment == "per_rollout"
                            else "task",
                            eval_every=max(args.rl_steps // 2, 1),
                            eval_init_states=args.periodic_eval_init_states,
                            eval_decoding="mean", seed=args.seed, progress=progress,
                            out=str(out / f"grpo_{mode}"))
        if mode == modes[0]:
            print(f"\n## GRPO config (mode {mode}; the others differ in tokens and "
                  "update_policy only)\n" + format_config(config))
        tokens = {"grpo": None, "uniform": "uniform", "extoken": selector}[mode]
        ev = dict(n_init_states=args.eval_init_states, seed=args.seed, progress=progress)
        evals[f"{mode}: warm-up"] = evaluate(mode_policy(mode, run), args.suite, tokens=tokens,
                                             **ev)
        results[mode], actor, trained_selector = run_mode(mode, run, config, selector=selector)
        actor.set_distribution(decoding="mean")
        tokens = trained_selector if mode == "extoken" else tokens
        evals[f"{mode}: after RL"] = evaluate(actor, args.suite, tokens=tokens, **ev)
        if mode == "extoken":
            chosen = {"warm-up": evals["extoken: warm-up"].tokens,
                      "after RL": evals["extoken: after RL"].tokens}
        lap(f"grpo_{mode}")

    print(f"\n## greedy success on {args.eval_init_states} eval init states per task")
    print("| policy | " + " | ".join(suite.task_names) + " | mean |")
    print("|---" * (len(suite.task_names) + 2) + "|")
    for name, res in evals.items():
        rates = res.per_task()
        print(f"| {name} | " + " | ".join(f"{rates[t]:.2f}" for t in suite.task_names)
              + f" | {res.mean:.2f} |")
    report["eval"] = {name: res.to_dict() for name, res in evals.items()}
    report["grpo"] = {mode: r.to_dict() for mode, r in results.items()}

    # plots and JSON -------------------------------------------------------------------
    fig, axes = plt.subplots(1, 3 if chosen else 2, figsize=(18 if chosen else 12, 4))
    ax_curve, ax_task = axes[0], axes[1]
    for mode, r in results.items():
        steps = [h["step"] for h in r.history]
        ax_curve.plot(steps, [h["train/success"] for h in r.history], label=f"{mode} (sampled)")
        ax_curve.plot([e["step"] for e in r.evals], [e["success"] for e in r.evals], "o--",
                      label=f"{mode} (greedy, {args.periodic_eval_init_states} eval states/task)")
    # the periodic evals use the first few eval states, the table and the middle panel
    # all of --eval-init-states: their step-0 values differ by that sampling alone
    ax_curve.set(xlabel="RL step", ylabel="success rate", ylim=(0, 1),
                 title=f"GRPO (sampled: train states; greedy: {args.periodic_eval_init_states} "
                       "eval states/task)")
    ax_curve.legend(fontsize=8)
    width = 0.8 / max(len(evals), 1)
    for i, (name, res) in enumerate(evals.items()):
        rates = res.per_task()
        ax_task.bar([t + i * width for t in range(len(suite.task_names))],
                    [rates[t] for t in suite.task_names], width, label=name)
    ax_task.set_xticks(range(len(suite.task_names)), suite.task_names, rotation=60,
                       fontsize=7)
    ax_task.set(ylabel="success rate", ylim=(0, 1),
                title=f"greedy success per task ({args.eval_init_states} eval states/task)")
    ax_task.legend(fontsize=7)
    if chosen:
        # which token the selector picks for each task (row) and layout (column)
        K = args.num_tokens
        cmap = matplotlib.colors.ListedColormap(plt.get_cmap("tab10").colors[:K])
        image = axes[2].imshow(chosen["after RL"], cmap=cmap, vmin=-0.5, vmax=K - 0.5,
                               aspect="auto", interpolation="nearest")
        axes[2].set_yticks(range(len(suite.task_names)), suite.task_names, fontsize=7)
        axes[2].set(xlabel="eval init state (layout)",
                    title="selector's argmax token after RL")
        fig.colorbar(image, ax=axes[2], label="token", ticks=range(K))  # exactly the K tokens
        report["selector_tokens"] = {k: v.tolist() for k, v in chosen.items()}
    fig.tight_layout()
    lap("eval")
    write_results(out, "summary", report, figure=fig, dpi=110)
    print(f"\nwrote {out / 'summary.json'} and {out / 'summary.png'}; seconds per stage: "
          f"{report['seconds']}")


if __name__ == "__main__":
    main()
