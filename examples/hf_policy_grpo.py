"""A transformers causal LM as the ExToken policy: demos, tokens, warm-up, GRPO, evaluation.

    python examples/hf_policy_grpo.py                       # a tiny random Llama, CPU, minutes
    python examples/hf_policy_grpo.py --model path/to/local/causal-lm --device cuda

The policy is :class:`~torchrl_extoken.modules.HFActor`: a ``transformers`` causal LM
whose prompt is the task's instruction followed by the exploration token (a special token
added to its vocabulary), then the state as one embedding and ``H`` action queries, read
out by the project's bin head. By default the LM is a tiny randomly initialised Llama (2
layers, built from a ``LlamaConfig`` with a word-level tokenizer over the suite's
instructions: nothing is downloaded); ``--model`` names a local ``save_pretrained``
directory instead. Stages:

1. expert demos on 2 tasks of the embedded ``spatial`` suite (train init states);
2. exploration tokens: per-task K-means over the demos' task-frame paths;
3. warm-up SFT of the HF policy on every demo, each with its cluster's token;
4. GRPO with a uniform token per group (ExToken's structured exploration), the recipe's
   settings (``RECIPE_GRPO``: Gaussian rollouts around the expected bin value);
5. greedy success on the eval init states, after the warm-up and after RL.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from torchrl_extoken.envs import get_suite
from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.modules import HFActor, word_tokenizer
from torchrl_extoken.recipes import (
    make_book,
    make_demos,
    parse_args_into,
    run_config,
    write_results,
)
from torchrl_extoken.training import chunk_dataset, format_config, train_grpo, warmup


@dataclasses.dataclass
class Args:
    model: str = ""
    """a local save_pretrained directory of a causal LM (and its tokenizer); empty: a tiny
    randomly initialised Llama built from a config"""
    device: str = "cpu"
    """where the warm-up and the GRPO update run: cpu, cuda, cuda:N or auto (the envs and
    the collection stay on the CPU)"""
    seed: int = 0
    suite: str = "spatial"
    tasks: str = "0,1"
    """comma-separated task ids or names of the suite"""
    demos_per_task: int = 30
    num_tokens: int = 3
    """K, exploration tokens per task"""
    chunk_size: int = 8
    """H, env steps per policy decision"""
    hidden_size: int = 64
    """hidden size of the tiny Llama (ignored with --model)"""
    num_layers: int = 2
    """layers of the tiny Llama (ignored with --model)"""
    warmup_steps: int = 400
    """SFT steps (batch 64)"""
    warmup_lr: float = 1e-3
    rl_steps: int = 4
    """GRPO steps"""
    budget: int = 32
    """B, rollouts per GRPO step (groups of 8)"""
    lr: float = 3e-5
    """GRPO learning rate"""
    eval_init_states: int = 10
    """eval init states per task"""
    out: str = "runs/hf_policy_grpo"


def make_hf_actor(args: Args, instructions: list[str]) -> HFActor:
    """The HF policy: ``--model``'s LM, or a tiny random Llama over a local word tokenizer."""
    kwargs = dict(num_tokens=args.num_tokens, instructions=instructions,
                  chunk_size=args.chunk_size, decoding="mean", seed=args.seed)
    if args.model:
        return HFActor.from_pretrained(args.model, **kwargs)
    import transformers

    tokenizer = word_tokenizer(instructions)
    config = transformers.LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=args.hidden_size,
        intermediate_size=2 * args.hidden_size, num_hidden_layers=args.num_layers,
        num_attention_heads=4, num_key_value_heads=4, max_position_embeddings=128)
    return HFActor.from_config(config, tokenizer, **kwargs)


def main(argv=None) -> dict:
    args, progress = parse_args_into(Args, argv, description=__doc__.split("\n\n")[0],
                                     progress_flag=True)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    tasks = [int(t) if t.strip().isdigit() else t.strip() for t in args.tasks.split(",")]
    suite = get_suite(args.suite)
    report: dict = {"args": dataclasses.asdict(args), "seconds": {}}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        report["seconds"][stage] = round(time.perf_counter() - clock, 1)
        clock = time.perf_counter()

    # the GRPO run's config and the policy first: a bad --device, --tasks or --model fails
    # here, before any work
    config = run_config("uniform", ["grpo"], suite=args.suite, tasks=tasks, steps=args.rl_steps,
                        rollouts_per_step=args.budget, lr=args.lr, eval_every=0,
                        seed=args.seed, device=args.device, progress=progress,
                        out=str(out / "grpo")).validate()
    actor = make_hf_actor(args, suite.instructions)
    params = sum(p.numel() for p in actor.parameters())
    print(f"HF policy: {type(actor.net.backbone).__name__}, {params / 1e6:.2f} M parameters, "
          f"prompt tokens {actor.net.max_prompt_tokens}, K={args.num_tokens}")

    tasks = config.env.task_ids(tasks)
    names = [suite.task_names[t] for t in tasks]
    report["tasks"] = names

    # 1.-2. demos and tokens ---------------------------------------------------------
    demos = make_demos(args.suite, args.demos_per_task, tasks=tasks, seed=args.seed,
                       progress=progress)
    book = make_book(demos, args.num_tokens, seed=args.seed)
    lap("demos_tokens")

    # 3. warm-up SFT of the HF policy on every demo, with its cluster's token ---------
    data = chunk_dataset(demos, args.chunk_size, tokens=book)
    result = warmup(actor, data, steps=args.warmup_steps, batch_size=64, lr=args.warmup_lr,
                    seed=args.seed, progress=progress, device=args.device)
    actor.to("cpu")
    print(f"warm-up: {len(data)} chunk samples, final BC loss "
          f"{result.history[-1]['loss_bc']:.3f}")
    lap("warmup")
    ev = dict(tokens="uniform", tasks=tasks, n_init_states=args.eval_init_states,
              seed=args.seed, progress=progress)
    evals = {"warm-up": evaluate(actor, args.suite, **ev)}
    lap("eval_warmup")

    # 4. GRPO with a uniform token per group -----------------------------------------
    print("\n## GRPO config\n" + format_config(config))
    grpo = train_grpo(config, actor)
    actor.to("cpu")
    lap("grpo")

    # 5. greedy success before and after RL ------------------------------------------
    evals["after RL"] = evaluate(actor, args.suite, **ev)
    lap("eval_rl")
    print(f"\n## greedy success on {args.eval_init_states} eval init states per task")
    print("| policy | " + " | ".join(names) + " | mean |")
    print("|---" * (len(names) + 2) + "|")
    for name, res in evals.items():
        rates = res.per_task()
        print(f"| HF policy, {name} | " + " | ".join(f"{rates[t]:.2f}" for t in names)
              + f" | {res.mean:.2f} |")
    report["eval"] = {name: res.to_dict() for name, res in evals.items()}
    report["success"] = {name: res.mean for name, res in evals.items()}
    report["grpo"] = grpo.to_dict()
    report["parameters"] = params
    write_results(out, "summary", report)
    print(f"\nwrote {out / 'summary.json'}; seconds per stage: {report['seconds']}")
    return report


if __name__ == "__main__":
    main()
