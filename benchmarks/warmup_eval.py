"""Warm-up policy evaluation: does token-conditioned SFT on a few demos per token work?

For every suite (``--suites``, default all four):

1. expert demos, ``--demos-per-task`` per task, on the *train* init states;
2. exploration tokens: per-task K-means (``--K``) with the default encoder
   (:class:`~torchrl_extoken.tokens.StatePathEncoder`, task frame);
3. the warm-up subset: the paper's 2 demos per token (6 for ``long``), closest to their
   centroid;
4. warm-up SFT of the token-conditioned :class:`~torchrl_extoken.modules.ExTokenActor` on
   that subset, and of the baseline (the same class, ``use_token=False``) on the very same
   demos, with the same steps, seed and optimiser;
5. evaluation on the *eval* init states (disjoint from train), argmax actions:

   * **uniform**: a uniform random token per episode;
   * **argmax-mode**: one token per task, the one with the best success on *train* init
     states (``--select-init-states`` per task): nothing is chosen on eval states;
   * **oracle**: best-of-K per eval init state, an *upper bound* (it picks the token after
     seeing the outcome), not a policy;
   * **baseline**: the unconditioned policy;

   and the behaviour-distinctness ratio: task-frame end-effector-path distance between
   tokens over the distance within a token (two sampled episodes, same init state).

   Uniform and argmax-mode episodes are read from the fixed-token sweep the oracle needs
   (argmax actions, deterministic env: the same episodes); ``--direct-rollouts`` rolls
   them out as well and records the agreement.

Success is ``"success"`` at the episode's end, which equals success at any time (the env
terminates on success).

Writes ``--out/warmup_eval.json`` (every number, the command, seeds, versions; rewritten
atomically after each suite) and ``--out/warmup_eval.png`` (bar plot), plus
``--out/warmup_eval.md`` (the table).

Usage::

    python benchmarks/warmup_eval.py                         # all suites, ~25 min on 2 cores
    python benchmarks/warmup_eval.py --suites spatial --warmup-steps 300 --eval-init-states 10
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from torchrl_extoken.envs import get_suite  # noqa: E402
from torchrl_extoken.envs.suite.suites import SUITES  # noqa: E402
from torchrl_extoken.evaluation import (  # noqa: E402
    SUCCESS_METRIC,
    evaluate,
    evaluate_tokens,
    token_distinctness,
    uniform_tokens,
)
from torchrl_extoken.objectives import TokenBCLoss  # noqa: E402
from torchrl_extoken.recipes import (  # noqa: E402
    argmax_mode_tokens,
    command_line,
    make_book,
    make_demos,
    make_warmup,
    source_fingerprint,
    versions,
    write_results,
)
from torchrl_extoken.tokens import cluster_quality  # noqa: E402

ROWS = ("uniform", "argmax_mode", "oracle", "baseline")
LABELS = {
    "uniform": "uniform token",
    "argmax_mode": "argmax-mode token (chosen on train states)",
    "oracle": "oracle best-of-K (upper bound)",
    "baseline": "baseline (no token)",
}


def _wrong_token_gap(actor, data, K: int, seed: int, n: int = 2048) -> float:
    """BC loss with a wrong token minus with the right one, on warm-up samples.

    A policy that ignores its token scores 0; the larger the gap, the more the token
    decides the action.
    """
    gen = torch.Generator().manual_seed(seed)
    probe = data[torch.randperm(data.batch_size[0], generator=gen)[:n]]
    wrong = probe.clone()
    shift = torch.randint(1, K, probe["exploration_token"].shape, generator=gen)
    wrong["exploration_token"] = (probe["exploration_token"] + shift) % K
    loss = TokenBCLoss(actor)
    with torch.no_grad():
        return float(loss(wrong)["loss_bc"] - loss(probe.clone())["loss_bc"])


def run_suite(suite: str, args, bar: tqdm) -> dict:
    """Demos, tokens, both warm-ups and every evaluation of one suite."""
    s = get_suite(suite)
    seed = args.seed
    times: dict[str, float] = {}

    def stage(name):
        bar.set_postfix_str(f"{suite}: {name}")
        times[name] = time.perf_counter()

    def done(name):
        times[name] = round(time.perf_counter() - times[name], 1)
        bar.update()

    stage("demos")
    demos = make_demos(suite, args.demos_per_task, seed=seed, progress=False)
    done("demos")

    stage("tokens")
    book = make_book(demos, args.K, seed=seed)
    quality = cluster_quality(book, demos)
    done("tokens")

    # one sample set for both policies (the baseline ignores the token entry), the same
    # steps, seed and optimiser
    stage("sft")
    run = make_warmup(demos, book, chunk_size=args.chunk_size,
                      per_cluster=args.warmup_per_cluster, steps=args.warmup_steps,
                      batch_size=args.batch_size, lr=args.lr, seed=seed,
                      instruction=args.instruction, progress=args.inner_progress)
    policies, data = run.policies, run.data
    sft = {}
    for name, hist in run.histories.items():
        tail = hist[-3:]
        sft[name] = {"final_loss_bc": float(np.mean([h["loss_bc"] for h in tail])),
                     "final_bin_accuracy": float(np.mean([h["bin_accuracy"] for h in tail])),
                     "first_loss_bc": hist[0]["loss_bc"]}
    sft["extoken"]["wrong_token_loss_gap"] = _wrong_token_gap(policies["extoken"], data,
                                                              args.K, seed)
    done("sft")
    times.pop("sft")
    times.update(run.seconds)

    ev = dict(n_init_states=args.eval_init_states, seed=seed, progress=args.inner_progress)
    tok = policies["extoken"]

    stage("select_on_train")
    # the argmax-mode token is chosen on TRAIN init states: nothing is tuned on eval states
    train_sweep, best = argmax_mode_tokens(tok, suite, args.K,
                                           n_init_states=args.select_init_states, seed=seed,
                                           progress=args.inner_progress)
    done("select_on_train")

    stage("eval")
    # every fixed token on every eval state: the oracle needs all of them. With argmax
    # actions and a deterministic env, token k on state i is one fixed episode, so the
    # uniform-token and argmax-mode results are read from this sweep (the uniform table is
    # the one evaluate(tokens="uniform") draws with the same seed) rather than rolled out
    # again; --direct-rollouts rolls them out too and records the agreement
    eval_sweep = evaluate_tokens(tok, suite, args.K, **ev)
    uniform = uniform_tokens(args.K, len(s.tasks), args.eval_init_states, seed)
    results = {
        "uniform": eval_sweep.select(uniform),
        "argmax_mode": eval_sweep.select(best),
        "oracle": eval_sweep.oracle(),
        "baseline": evaluate(policies["baseline"], suite, tokens=None, **ev),
    }
    results["uniform"].token_source = "uniform"
    agreement = None
    if args.direct_rollouts:
        direct = {"uniform": evaluate(tok, suite, tokens="uniform", **ev),
                  "argmax_mode": evaluate(tok, suite, tokens=best, **ev)}
        agreement = {k: float((direct[k].success == results[k].success).float().mean())
                     for k in direct}
        results.update(direct)
    done("eval")

    stage("distinctness")
    dist = token_distinctness(tok, suite, args.K, split="eval",
                              n_init_states=args.distinct_init_states, seed=seed,
                              progress=args.inner_progress)
    done("distinctness")

    out = {name: results[name].to_dict() for name in ROWS}
    out["argmax_mode"]["chosen_on"] = (
        f"train init states ({args.select_init_states} per task), best success rate per "
        "task, ties to the lowest token id")
    out["oracle"]["note"] = ("upper bound: best of K tokens per eval init state, chosen after "
                             "the outcome")
    if not args.direct_rollouts:
        how = "read from the fixed-token eval sweep (the same deterministic episodes)"
        out["uniform"]["how"] = how + ", with the seeded table of evaluate(tokens='uniform')"
        out["argmax_mode"]["how"] = how
    return {
        "tasks": s.task_names,
        "max_steps": s.max_steps,
        "success": {name: results[name].mean for name in ROWS},
        "per_task": {name: results[name].per_task() for name in ROWS},
        "results": out,
        "argmax_mode_token": dict(zip(s.task_names, best.tolist())),
        "direct_rollout_agreement": agreement,
        "train_sweep": train_sweep.to_dict(),
        "eval_sweep": eval_sweep.to_dict(),
        "distinctness": dist.to_dict(),
        "token_quality_nmi": quality["mean"]["nmi"],
        "warmup": {"demos_per_cluster": run.per_cluster, "n_demos": int(run.subset.batch_size[0]),
                   "n_samples": int(data.batch_size[0]), **sft},
        "expert_success_train": float(demos.td["success"].float().mean()),
        "seconds": times,
    }


def format_table(payload: dict) -> str:
    """The results as a Markdown table."""
    c = payload["config"]
    lines = [
        f"Success on {c['eval_init_states']} eval init states per task (disjoint from train), "
        f"argmax actions, metric: {payload['metric']}. Warm-up: {c['warmup_steps']} SFT steps "
        f"(batch {c['batch_size']}, lr {c['lr']}) on the warm-up subset (2 demos per token, 6 for "
        f"long), K={c['K']}, seed {c['seed']}.",
        "",
        "| suite | uniform | argmax-mode (chosen on train) | oracle best-of-K (upper bound) "
        "| baseline (no token) | distinctness ratio (between / within) |",
        "|---|---|---|---|---|---|",
    ]
    for suite, r in payload["suites"].items():
        sr, d = r["success"], r["distinctness"]
        lines.append(
            f"| {suite} | {sr['uniform']:.3f} | {sr['argmax_mode']:.3f} | {sr['oracle']:.3f} | "
            f"{sr['baseline']:.3f} | {d['ratio']:.2f} ({d['between_m'] * 100:.1f} / "
            f"{d['within_m'] * 100:.1f} cm) |")
    if payload["suites"]:
        means = {k: np.mean([r["success"][k] for r in payload["suites"].values()]) for k in ROWS}
        ratio = np.mean([r["distinctness"]["ratio"] for r in payload["suites"].values()])
        lines.append(f"| **mean** | {means['uniform']:.3f} | {means['argmax_mode']:.3f} | "
                     f"{means['oracle']:.3f} | {means['baseline']:.3f} | {ratio:.2f} |")
    lines += ["", f"Command: `{payload['command']}`; wall time {payload['seconds']:.0f} s.", ""]
    return "\n".join(lines)


def plot(payload: dict):
    """Grouped bars: success per suite and evaluation; the oracle is hatched (upper bound)."""
    suites = list(payload["suites"])
    fig, (ax, ax_d) = plt.subplots(1, 2, figsize=(12, 4.2),
                                   gridspec_kw={"width_ratios": [3, 1.2]})
    width = 0.2
    x = np.arange(len(suites))
    colors = {"uniform": "tab:blue", "argmax_mode": "tab:green", "oracle": "tab:gray",
              "baseline": "tab:orange"}
    for j, name in enumerate(ROWS):
        vals = [payload["suites"][s]["success"][name] for s in suites]
        bars = ax.bar(x + (j - 1.5) * width, vals, width, label=LABELS[name], color=colors[name],
                      hatch="//" if name == "oracle" else None,
                      alpha=0.55 if name == "oracle" else 1.0, edgecolor="black", linewidth=0.5)
        ax.bar_label(bars, fmt="%.2f", fontsize=7, padding=1)
    ax.set_xticks(x, suites)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (eval init states)")
    c = payload["config"]
    ax.set_title(f"warm-up SFT ({c['warmup_steps']} steps), {c['eval_init_states']} eval "
                 "states/task", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    ratios = [payload["suites"][s]["distinctness"]["ratio"] for s in suites]
    bars = ax_d.bar(suites, ratios, color="tab:purple")
    ax_d.bar_label(bars, fmt="%.2f", fontsize=7, padding=1)
    ax_d.axhline(1.0, color="black", linestyle="--", linewidth=0.8)
    ax_d.set_title("EE-path distance: between / within token", fontsize=10)
    fig.tight_layout()
    return fig


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    p.add_argument("--seed", type=int, default=0,
                   help="seeds demos, K-means, policy init, SFT batches and evaluation")
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--K", type=int, default=6)
    p.add_argument("--warmup-per-cluster", type=int, default=None,
                   help="demos per token; default: the suite's (2, or 6 for long)")
    p.add_argument("--chunk-size", type=int, default=8)
    p.add_argument("--instruction", default="hash", choices=("hash", "task_id"))
    # 2000 x 64 costs what 1200 x 128 does here, and the policy then uses its token far more
    # (wrong-token BC-loss gap 0.38 vs 0.07 nats on spatial)
    p.add_argument("--warmup-steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-init-states", type=int, default=50)
    p.add_argument("--select-init-states", type=int, default=10,
                   help="train init states per task used to pick the argmax-mode token")
    p.add_argument("--distinct-init-states", type=int, default=5,
                   help="eval init states per task for the distinctness ratio")
    p.add_argument("--direct-rollouts", action="store_true",
                   help="also roll out the uniform and argmax-mode policies instead of reading "
                        "them from the fixed-token sweep (adds 2 evaluations per suite)")
    p.add_argument("--inner-progress", action="store_true",
                   help="also show the per-stage SFT and evaluation bars")
    p.add_argument("--out", default="results/warmup")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # tiny models on shared cores: more threads only contend

    out = Path(args.out)
    payload = {
        "benchmark": "warmup_eval",
        "command": command_line(),
        "metric": SUCCESS_METRIC,
        "config": {k: v for k, v in vars(args).items() if k not in ("out", "inner_progress")},
        "seeds": {"demos": args.seed, "kmeans": args.seed, "policy_init": args.seed,
                  "sft_batches": args.seed, "eval_uniform_tokens": args.seed,
                  "distinctness_action_sampling": [args.seed, args.seed + 1]},
        "versions": versions(),
        "source_sha1": source_fingerprint(),
        "torch_threads": torch.get_num_threads(),
        "suites": {},
    }
    t0 = time.perf_counter()
    stages = 6  # demos, tokens, both SFTs, selection, evaluation, distinctness
    bar = tqdm(total=stages * len(args.suites), desc="warmup_eval", unit="stage")
    for suite in args.suites:
        payload["suites"][suite] = run_suite(suite, args, bar)
        payload["seconds"] = time.perf_counter() - t0
        # written after every suite: an interrupted run keeps what it measured
        write_results(out, "warmup_eval", payload)
        tqdm.write(f"{suite}: " + ", ".join(
            f"{k} {v:.3f}" for k, v in payload["suites"][suite]["success"].items())
            + f", distinctness {payload['suites'][suite]['distinctness']['ratio']:.2f}")
    bar.close()
    payload["seconds"] = time.perf_counter() - t0
    table = format_table(payload)
    fig = plot(payload)
    write_results(out, "warmup_eval", payload, table=table, figure=fig, dpi=120)
    plt.close(fig)
    print(table)


if __name__ == "__main__":
    main()
