"""ExToken on the embedded LIBERO-like suite, from demos to a warmed-up policy's evaluation.

    python examples/libero_like_grpo.py                  # small default: spatial suite
    python examples/libero_like_grpo.py --suite long --warmup-steps 3000

It runs every ExToken stage that exists so far. **It runs no GRPO yet**: the name is
the pipeline's, and the GRPO stage (structured exploration with a token held fixed per
rollout, and the REINFORCE-trained selector) is the next issue, built on the same
factories (:mod:`torchrl_extoken.recipes`). Stages (each prints a table and lands in
``--out`` as JSON and PNG):

1. expert demos from the scripted multimodal experts (train init states only);
2. env throughput of the batched TorchRL env;
3. exploration tokens: per-task K-means over task-frame trajectory embeddings, with
   their NMI against the experts' true modes;
4. token-conditioned warm-up SFT on n demos per token (the paper's 2, or 6 for long),
   and the unconditioned baseline on the very same demos;
5. evaluation on the disjoint eval init states: a uniform token, the argmax-mode token
   per task (chosen on train init states), and the baseline.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_extoken.envs import get_suite  # noqa: E402
from torchrl_extoken.envs.demos import format_success_table  # noqa: E402
from torchrl_extoken.evaluation import evaluate  # noqa: E402
from torchrl_extoken.recipes import (  # noqa: E402
    argmax_mode_tokens,
    make_book,
    make_demos,
    make_env,
    make_warmup,
    write_results,
)
from torchrl_extoken.tokens import cluster_quality, format_quality_table  # noqa: E402


@dataclasses.dataclass
class Args:
    suite: str = "spatial"
    """suite of the embedded benchmark: spatial, object, goal or long"""
    seed: int = 0
    demos_per_task: int = 50
    """expert demos per task (LIBERO ships 50)"""
    num_tokens: int = 6
    """K, exploration tokens per task (the paper's K=6)"""
    warmup_per_cluster: int | None = None
    """warm-up demos per token; default: the suite's (2, or 6 for long)"""
    chunk_size: int = 8
    """H, env steps per policy decision"""
    warmup_steps: int = 1500
    batch_size: int = 128
    lr: float = 3e-4
    eval_init_states: int = 20
    """eval init states per task (the eval split holds 50, disjoint from train)"""
    select_init_states: int = 10
    """train init states per task used to pick the argmax-mode token"""
    throughput_seconds: float = 1.0
    out: str = "runs/libero_like_grpo"


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for field in dataclasses.fields(Args):
        flag = "--" + field.name.replace("_", "-")
        # every field's default has its type, except the optional ints (default None)
        kind = int if field.default is None else type(field.default)
        parser.add_argument(flag, type=kind, default=field.default)
    return Args(**vars(parser.parse_args()))


def env_steps_per_second(suite: str, seconds: float, num_envs: int = 16) -> float:
    env = make_env(suite, num_envs, instruction_key=None, seed=0)
    td, steps, t0 = env.reset(), 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        td.set("action", torch.rand(num_envs, 4) * 2 - 1)
        _, td = env.step_and_maybe_reset(td)
        steps += 1
    return steps * num_envs / (time.perf_counter() - t0)


def main() -> None:
    args = parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suite = get_suite(args.suite)
    report: dict = {"args": dataclasses.asdict(args), "tasks": suite.task_names}
    t_start = time.perf_counter()

    # 1. expert demos ------------------------------------------------------------------
    demos = make_demos(args.suite, args.demos_per_task, seed=args.seed, path=out / "demos")
    print("\n## expert demos (train init states)\n" + format_success_table(demos))
    report["expert_success"] = float(demos.td["success"].float().mean())

    # 2. env throughput ----------------------------------------------------------------
    sps = env_steps_per_second(args.suite, args.throughput_seconds)
    print(f"\n## env throughput: {sps:,.0f} env-steps/s (LiberoLikeEnv, N=16, one process)")
    report["env_steps_per_s_N16"] = sps

    # 3. exploration tokens (task-frame encoder: embeddings capture behaviour, not layout)
    book = make_book(demos, args.num_tokens, seed=args.seed, path=out / "token_book.pt")
    quality = cluster_quality(book, demos)
    print("\n## token quality vs the experts' true modes\n" + format_quality_table(quality))
    report["token_quality"] = quality

    # 4. warm-up SFT: token-conditioned, and the baseline on the very same demos ------
    run = make_warmup(demos, book, chunk_size=args.chunk_size, per_cluster=args.warmup_per_cluster,
                      steps=args.warmup_steps, batch_size=args.batch_size, lr=args.lr,
                      seed=args.seed, checkpoint_dir=out)
    print(f"\n## warm-up on {run.subset.batch_size[0]} demos ({run.per_cluster} per token), "
          f"{len(run.data)} chunk samples")
    policies, histories = run.policies, run.histories
    report["warmup_history"] = histories

    # 5. evaluation on the eval init states --------------------------------------------
    # The argmax-mode token of each task is picked on train init states, so nothing is
    # chosen on the states it is then scored on.
    _, best = argmax_mode_tokens(policies["extoken"], args.suite, book.K,
                                 n_init_states=args.select_init_states, seed=args.seed)
    ev = dict(n_init_states=args.eval_init_states, seed=args.seed)
    evals = {
        "uniform token": evaluate(policies["extoken"], args.suite, tokens="uniform", **ev),
        "argmax-mode token": evaluate(policies["extoken"], args.suite, tokens=best, **ev),
        "baseline (no token)": evaluate(policies["baseline"], args.suite, tokens=None, **ev),
    }
    print(f"\n## success on {args.eval_init_states} eval init states per task")
    print("| policy | " + " | ".join(suite.task_names) + " | mean |")
    print("|---" * (len(suite.task_names) + 2) + "|")
    for name, res in evals.items():
        rates = res.per_task()
        print(f"| {name} | " + " | ".join(f"{rates[t]:.2f}" for t in suite.task_names)
              + f" | {res.mean:.2f} |")
    report["eval"] = {name: res.to_dict() for name, res in evals.items()}
    report["argmax_mode_token"] = best.tolist()
    report["seconds"] = time.perf_counter() - t_start

    # plots and JSON -------------------------------------------------------------------
    fig, (ax_loss, ax_eval) = plt.subplots(1, 2, figsize=(11, 4))
    for name, hist in histories.items():
        steps = [h["step"] for h in hist]
        ax_loss.plot(steps, [h["loss_bc"] for h in hist], label=name)
    ax_loss.set(xlabel="warm-up step", ylabel="BC loss (NLL per action element)",
                title="warm-up SFT")
    ax_loss.legend()
    names = list(evals)
    ax_eval.bar(range(len(names)), [evals[n].mean for n in names], color=["C0", "C1", "C2"])
    ax_eval.set_xticks(range(len(names)), names, rotation=15)
    ax_eval.set(ylabel="success rate", ylim=(0, 1),
                title=f"{args.suite}: eval init states ({args.eval_init_states}/task)")
    fig.tight_layout()
    write_results(out, "summary", report, figure=fig, dpi=110)
    print(f"\nwrote {out / 'summary.json'} and {out / 'summary.png'} "
          f"in {report['seconds']:.0f}s")


if __name__ == "__main__":
    main()
