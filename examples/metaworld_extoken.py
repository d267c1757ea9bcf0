"""ExToken on Meta-World: the same pipeline as the embedded suite's, on a foreign benchmark.

    pip install -e ".[metaworld]"
    python examples/metaworld_extoken.py                          # 3 tasks x 3 modes: over an hour on 2 cores
    python examples/metaworld_extoken.py --tasks push-v3 --modes grpo --budget 128 \
        --rl-steps 20 --eval-init-states 200        # one task, one mode: ~25 min on 2 cores

Nothing here is Meta-World-specific but the first two lines of ``main``: the env spec
(:func:`~torchrl_extoken.envs.metaworld_env_spec`, Meta-World v3 through TorchRL's
``GymWrapper``, init state ``k`` = reset seed ``k``, held-out seeds from 1,000,000) and
the demos (Meta-World's own scripted policies, run through the same env, with Gaussian
action noise of std ``--action-noise``). Stages, top to bottom:

1. demos of the scripted policies on the train seeds;
2. exploration tokens, K per task (``--num-tokens``, or ``auto``: chosen per task by an
   unsupervised criterion; the scripted policies have one mode, so the tokens split the
   noise-driven spread of their paths);
3. warm-up SFT on every demo with its token, the unconditioned baseline on the same
   demos, and the token selector on (initial observation -> token);
4. GRPO from copies of the warm-up policies, per ``--modes`` entry (``grpo``,
   ``uniform``, ``extoken``);
5. evaluation on the held-out seeds before and after RL, greedy (the deployed policy) and
   sampled (the rollout distribution GRPO learns from), and the env's throughput inside
   the pipeline next to a bare ``env.step`` loop.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl_extoken.analysis import paired_bootstrap, success_ci  # noqa: E402
from torchrl_extoken.envs import (  # noqa: E402
    metaworld_demos,
    metaworld_env_spec,
    metaworld_task_env,
)
from torchrl_extoken.evaluation import evaluate  # noqa: E402
from torchrl_extoken.recipes import (  # noqa: E402
    make_book,
    make_selector,
    make_warmup,
    mode_policy,
    parse_args_into,
    run_config,
    run_mode,
    write_results,
)
from torchrl_extoken.training import format_config  # noqa: E402


@dataclasses.dataclass
class Args:
    tasks: str = "reach-v3,push-v3,button-press-topdown-v3"
    """comma-separated Meta-World v3 tasks (or MT10)"""
    seed: int = 0
    demos_per_task: int = 30
    """scripted demos per task, on train seeds 0..demos_per_task - 1"""
    action_noise: float = 0.1
    """std of the Gaussian noise added to the scripted actions (the box is [-1, 1])"""
    max_steps: int = 150
    """episode length (Meta-World allows 500)"""
    num_tokens: str = "3"
    """K per task, or "auto" (chosen per task, up to 6)"""
    chunk_size: int = 8
    """H, env steps per policy decision"""
    warmup_steps: int = 3000
    """SFT steps per policy (batch 128, lr 3e-4): a start that leaves RL room"""
    selector_warmup_steps: int = 200
    modes: str = "grpo,uniform,extoken"
    """comma-separated RL modes"""
    budget: int = 64
    """B, rollouts per RL step (groups of 8)"""
    rl_steps: int = 15
    lr: float = 1e-4
    """GRPO learning rate"""
    noise_std: float = 0.1
    """std of the Gaussian rollout noise around the policy's mean action"""
    eval_init_states: int = 50
    """held-out seeds per task, for the before/after table (greedy and sampled)"""
    periodic_eval_init_states: int = 10
    throughput_steps: int = 2000
    """env steps of the bare env.step loop the pipeline's throughput is compared with"""
    out: str = "runs/metaworld_extoken"


def bare_steps_per_second(task: str, steps: int, seed: int) -> float:
    """A bare gymnasium loop on one Meta-World env, random actions, resets on episode end."""
    env = metaworld_task_env(task)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t0, n = time.perf_counter(), 0
    while n < steps:
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4))
        n += 1
        if terminated or truncated or n % 150 == 0:
            env.reset(seed=seed + n)
    return n / (time.perf_counter() - t0)


def main() -> None:
    args, progress = parse_args_into(Args, description=__doc__.split("\n\n")[0], progress_flag=True)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = args.tasks.split(",") if args.tasks != "MT10" else "MT10"
    # held-out seeds: init state k of the eval split is reset seed 1_000_000 + k
    spec = metaworld_env_spec(tasks, max_steps=args.max_steps,
                              n_init_states=max(50, args.eval_init_states))
    report: dict = {"args": dataclasses.asdict(args), "tasks": list(spec.task_names),
                    "seconds": {}}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        report["seconds"][stage] = round(time.perf_counter() - clock, 1)
        clock = time.perf_counter()

    # 1. demos of Meta-World's scripted policies, through the contract env -------------
    demos = metaworld_demos(list(spec.task_names), args.demos_per_task,
                            action_noise=args.action_noise, seed=args.seed,
                            max_steps=args.max_steps, path=out / "demos", progress=progress)
    rates = {name: float(demos.td["success"][demos.task_indices(t)].float().mean())
             for t, name in enumerate(spec.task_names)}
    print("\n## scripted demos (train seeds): success per task\n" +
          "\n".join(f"- {name}: {r:.2f}" for name, r in rates.items()))
    report["demo_success"] = rates
    lap("demos")

    # 2. exploration tokens ----------------------------------------------------------
    K = "auto" if args.num_tokens == "auto" else int(args.num_tokens)
    book = make_book(demos, K, seed=args.seed, path=out / "token_book.pt")
    report["tokens_per_task"] = {name: book.num_tokens(t)
                                 for t, name in enumerate(spec.task_names)}
    print(f"\n## tokens per task: {report['tokens_per_task']}")
    lap("tokens")

    # 3. warm-up: the baseline (grpo), the token policy (uniform, extoken), the selector
    modes = args.modes.split(",")
    run = make_warmup(demos, book, chunk_size=args.chunk_size, steps=args.warmup_steps,
                      seed=args.seed, instruction="task_id", demos_used="all",
                      decoding="mean", checkpoint_dir=out, progress=progress,
                      baseline="grpo" in modes, token_policy=modes != ["grpo"])
    selector = None
    if "extoken" in modes:
        selector, selector_warmup = make_selector(demos, book,
                                                  steps=args.selector_warmup_steps,
                                                  seed=args.seed)
        print(f"selector warm-up: {selector_warmup.summary()}")
    lap("warmup")

    # 4./5. GRPO per mode; held-out evaluation before and after, greedy and sampled ------
    def held_out(actor, tokens, sampled: bool):
        if sampled:  # the rollouts' own distribution: what GRPO sees
            actor.set_distribution(sampling="gaussian", noise_std=args.noise_std,
                                   temperature=1.0)
        actor.set_distribution(decoding="mean")
        return evaluate(actor, spec, tokens=tokens, n_init_states=args.eval_init_states,
                        seed=args.seed, deterministic=not sampled, progress=progress,
                        num_envs=min(50, args.eval_init_states * spec.num_tasks))

    results, evals, throughput = {}, {}, {}
    for mode in modes:
        # the recipe's selector training (RECIPE_SELECTOR): per-rollout tokens, the
        # same-state baseline, T=1, an entropy bonus, 5 steps at 3e-4
        config = run_config(mode, ["selector"], suite=spec, steps=args.rl_steps,
                            rollouts_per_step=args.budget, lr=args.lr, sampling="gaussian",
                            noise_std=args.noise_std, eval_every=max(args.rl_steps // 3, 1),
                            eval_init_states=args.periodic_eval_init_states,
                            eval_decoding="mean", seed=args.seed, progress=progress,
                            out=str(out / f"grpo_{mode}"))
        if mode == modes[0]:
            print(f"\n## GRPO config (mode {mode}; the others differ in tokens and "
                  "update_policy only)\n" + format_config(config))
        tokens = {"grpo": None, "uniform": "uniform", "extoken": selector}[mode]
        for kind in ("greedy", "sampled"):
            evals[f"{mode}: warm-up, {kind}"] = held_out(mode_policy(mode, run), tokens,
                                                         kind == "sampled")
        results[mode], actor, trained = run_mode(mode, run, config, selector=selector)
        tokens = trained if mode == "extoken" else tokens
        for kind in ("greedy", "sampled"):
            evals[f"{mode}: after RL, {kind}"] = held_out(actor, tokens, kind == "sampled")
        steps = results[mode].history[-1]["charts/interactions"]
        throughput[mode] = steps / max(results[mode].wall_time["collect"], 1e-9)
        lap(f"grpo_{mode}")

    n_eval = args.eval_init_states
    print(f"\n## held-out success ({n_eval} eval seeds per task; 95% interval)")
    print("| policy | " + " | ".join(spec.task_names) + " | mean |")
    print("|---" * (spec.num_tasks + 2) + "|")
    table = {}
    for name, res in evals.items():
        per_task = {task: success_ci(res.success[row].float())._asdict()
                    for row, task in enumerate(res.task_names)}
        table[name] = {"per_task": per_task,
                       "mean": success_ci(res.success.float().reshape(-1))._asdict()}
        cells = [f"{c['mean']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}]" for c in per_task.values()]
        print(f"| {name} | " + " | ".join(cells) + f" | {table[name]['mean']['mean']:.2f} |")
    report["held_out"] = table
    # the gain of RL on the same held-out seeds: after - before, paired by seed
    print("\n## RL's gain on the same held-out seeds (after - before; paired bootstrap 95%)")
    gains = {}
    for mode in results:
        for kind in ("greedy", "sampled"):
            after = evals[f"{mode}: after RL, {kind}"].success.float().reshape(1, -1)
            before = evals[f"{mode}: warm-up, {kind}"].success.float().reshape(1, -1)
            g = paired_bootstrap(after, before, seed=args.seed)
            gains[f"{mode}, {kind}"] = g._asdict()
            print(f"- {mode}, {kind}: {g.mean:+.3f} [{g.lo:+.3f}, {g.hi:+.3f}] "
                  f"({after.shape[1]} episodes)")
    report["gains"] = gains
    report["eval"] = {name: {**res.to_dict(), "episodes": res.success.int().tolist()}
                      for name, res in evals.items()}
    report["grpo"] = {mode: r.to_dict() for mode, r in results.items()}

    bare = bare_steps_per_second(spec.task_names[0], args.throughput_steps, args.seed)
    report["throughput"] = {"bare_env_steps_per_s": bare,
                            "pipeline_env_steps_per_s": throughput,
                            "note": "pipeline: env steps of the GRPO collection divided by "
                                    "its wall time (policy, chunking, TorchRL and worker "
                                    "transport included, on every core the collector uses); "
                                    "bare: one gymnasium env, random actions, this process"}
    print(f"\n## throughput: bare env.step {bare:.0f} env-steps/s; inside GRPO's collection "
          + ", ".join(f"{m} {v:.0f}" for m, v in throughput.items()) + " env-steps/s")

    fig, ax = plt.subplots(1, 1, figsize=(7, 4))
    for mode, r in results.items():
        ax.plot([h["charts/interactions"] for h in r.history],
                [h["train/success"] for h in r.history], label=f"{mode} (sampled, train)")
        ax.plot([e["interactions"] for e in r.evals], [e["success"] for e in r.evals], "o--",
                label=f"{mode} (greedy, held-out)")
    ax.set(xlabel="env interactions", ylabel="success rate", ylim=(0, 1),
           title=f"GRPO on Meta-World ({', '.join(spec.task_names)})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    lap("eval")
    write_results(out, "summary", report, figure=fig, dpi=110)
    print(f"\nwrote {out / 'summary.json'} and {out / 'summary.png'}; seconds per stage: "
          f"{report['seconds']}")


if __name__ == "__main__":
    main()
