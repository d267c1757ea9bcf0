"""Why GRPO stalls at the recipe's start: gradient scale, success per task and mode, stacking stages.

"RL that climbs" (#31), diagnosis before tuning. From the recipe's RL start (warm-up seed
0, ``results/rl_start/spatial``), on spatial's 500 held-out eval states:

1. **sharpness**: how peaked the baseline's 256-bin distributions are on the demo
   states, and what that does to the two rollout distributions' gradients. The
   Gaussian rollout's log-prob reaches the logits only through the expected bin value
   ``mu = sum p_i c_i``, whose Jacobian ``p_i (c_i - mu)`` shrinks with the bins' spread;
   the bins' own log-prob has the gradient ``onehot(b) - p``. Each is reported as the
   mean per-element norm over the logits, beside a contrast warm-up of
   ``--contrast-steps`` SFT steps (the weaker, older kind of start that did climb);
2. **success**: greedy (expected-value decoding, what evaluation deploys) and sampled
   (the Gaussian rollouts of std 0.1 GRPO explores with) success per task and per
   executed mode (the book's nearest cluster);
3. **stages**: for the stacking tasks, where the policy's episodes fail (reach, grasp,
   lift, over the target, place; ``evaluation.stages``) against the scripted expert's on
   the same eval states, with the median step each stage is first reached;
4. **the few-shot start** (``--fewshot``): ``FEW_SHOT_START`` (K=3, 2 demos per cluster,
   2,000 SFT steps) built for seed 0 and evaluated greedily under the recipe's
   expected-value decoding and under per-bin argmax;
5. **capacity** (``--capacity``): BC on the stacking tasks alone, with the recipe's 50
   demos per task, with 10x the demos, and with a wider and deeper net, each for the
   same SFT steps (``--capacity-steps``, default the recipe's 12,000; on two tasks, 6,000
   already gives each task 2.5x the updates the recipe's ten-task SFT does): the greedy
   success they reach tells a policy limit from an RL limit.

Writes ``results/rl_climb/diagnosis/diagnosis.json`` and ``diagnosis.md``; parts already
in the JSON are not rerun (``--redo`` reruns them).

Usage::

    python benchmarks/rl_diagnosis.py                 # sharpness, success, stages (~10 min)
    python benchmarks/rl_diagnosis.py --capacity      # + the BC capacity check (~40 min)
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_extoken.envs import get_suite, init_states
from torchrl_extoken.envs.suite.experts import rollout_experts
from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.evaluation.behaviour import executed_modes
from torchrl_extoken.evaluation.stages import carry_stages, stage_table
from torchrl_extoken.recipes import (
    FEW_SHOT_START,
    RECIPE_WARMUP_STEPS,
    make_demos,
    make_warmup,
    prepare_rl,
    start_path,
)
from torchrl_extoken.recipes.reporting import command_line, source_fingerprint, versions
from torchrl_extoken.training import chunk_dataset
from torchrl_extoken.utils import atomic_write, atomic_write_json

SUITE = "spatial"
#: the rollout distribution GRPO explores with in RECIPE_GRPO_V1
NOISE_STD = 0.1


def sharpness(actor, data, n: int = 4096, seed: int = 0) -> dict:
    """Per-element spread of the bin distributions and the two log-probs' logit gradients."""
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(data.batch_size[0], generator=gen)[:n]
    with torch.no_grad():
        dist = actor.get_dist(data[idx].clone())
        p = dist.logits.exp()                                    # [n, H, A, bins]
        centres = dist.decode(torch.arange(dist.num_bins))
        mu = (p * centres).sum(-1, keepdim=True)
        spread = ((p * (centres - mu) ** 2).sum(-1)).sqrt()      # std of the bin distribution
        entropy = -(p * dist.logits).sum(-1)
        jac = (p * (centres - mu)).pow(2).sum(-1).sqrt()         # |d mu / d logits|
        # E|eps| / sigma^2 = sqrt(2 / pi) / sigma: the Gaussian score per unit of mu
        gauss = math.sqrt(2 / math.pi) / NOISE_STD * jac
        # E_b |onehot(b) - p| = sum_b p_b sqrt(1 - 2 p_b + sum_j p_j^2)
        sq = p.pow(2).sum(-1, keepdim=True)
        bins = (p * (1 - 2 * p + sq).clamp_min(0).sqrt()).sum(-1)
        top = p.max(-1).values
    q = lambda x: {"mean": float(x.mean()), "median": float(x.median()),  # noqa: E731
                   "p90": float(x.flatten().quantile(0.9))}
    return {"bin_std": q(spread), "bin_entropy": q(entropy), "top_bin_prob": q(top),
            "mean_jacobian_norm": q(jac), "gaussian_logit_grad_norm": q(gauss),
            "bins_logit_grad_norm": q(bins),
            "gaussian_over_bins": float(gauss.mean() / bins.mean()),
            "bin_width": float(2 / dist.num_bins), "samples": int(len(idx))}


def success_part(actor, book, demos) -> dict:
    """Greedy and sampled success per task and per executed mode on all 500 eval states."""
    suite = get_suite(SUITE)
    out = {}
    for label, kwargs in (("greedy", dict(deterministic=True)),
                          ("sampled", dict(deterministic=False))):
        actor.set_distribution(decoding="mean", sampling="gaussian", noise_std=NOISE_STD)
        res = evaluate(actor, SUITE, tokens=None, split="eval", n_init_states=50, seed=0,
                       record_paths=True, progress=False, **kwargs)
        modes = executed_modes(res, book, demos)
        per_mode = {}
        for r, t in enumerate(res.task_ids):
            names = suite.tasks[t].modes
            per_mode[suite.task_names[t]] = {
                names[m]: {"n": int((modes[r] == m).sum()),
                           "success": float(res.success[r][modes[r] == m].float().mean())
                           if (modes[r] == m).any() else None}
                for m in range(len(names))}
        out[label] = {"success": res.mean, "per_task": res.per_task(), "per_mode": per_mode,
                      "mean_length": float(res.lengths.float().mean()),
                      "timeouts": float(((~res.success) & (res.lengths >= res.max_steps))
                                        .float().mean())}
        out[f"_{label}_result"] = res
    return out


def stacking_tasks() -> list[int]:
    suite = get_suite(SUITE)
    return [t for t, task in enumerate(suite.tasks)
            if getattr(task, "onto", None) not in (None, "plate", "zone")]


def stages_part(results: dict) -> dict:
    """Stage fractions of the stacking tasks: the policy (greedy, sampled) and the expert."""
    suite = get_suite(SUITE)
    out = {}
    rng = np.random.default_rng(0)
    for t in stacking_tasks():
        task = suite.tasks[t]
        rows = {}
        for label in ("greedy", "sampled"):
            res = results[f"_{label}_result"]
            r = res.task_ids.index(t)
            rows[f"policy {label}"] = carry_stages(task, res.state_paths[r], res.lengths[r],
                                                   max_steps=res.max_steps).fractions()
        layouts, variants = init_states(SUITE, t, "eval")
        inits, modes = [], []
        for i in range(50):
            for m in np.flatnonzero(task.feasible_modes(layouts[i], variants[i])):
                inits.append(i)
                modes.append(int(m))
        ex = rollout_experts(SUITE, t, inits, modes, split="eval", rng=rng)
        rows["expert (every feasible mode)"] = carry_stages(
            task, ex["states"], ex["length"], max_steps=suite.max_steps).fractions()
        out[suite.task_names[t]] = rows
    return out


def capacity_part(demos_small, seed: int, steps: int, progress) -> dict:
    """BC on the stacking tasks alone: 50 demos per task, 10x the demos, a wider net."""
    tasks = stacking_tasks()
    big = make_demos(SUITE, 500, seed=seed + 1, tasks=tasks, progress=progress)
    variants = {"50 demos, recipe net": (demos_small, {}),
                "500 demos, recipe net": (big, {}),
                "50 demos, wide net (d_model 128, 4 layers)": (
                    demos_small, {"d_model": 128, "num_layers": 4})}
    from torchrl_extoken.recipes import make_book

    out = {}
    for label, (demos, net) in variants.items():
        t0 = time.perf_counter()
        book = make_book(demos, K=3, seed=seed)
        run = make_warmup(demos, book, steps=steps, seed=seed, instruction="task_id",
                          demos_used="all", decoding="mean", token_policy=False,
                          net_kwargs=net, progress=progress)
        actor = run.policies["baseline"]
        res = evaluate(actor, SUITE, tokens=None, split="eval", n_init_states=50,
                       tasks=tasks, seed=0, progress=False)
        out[label] = {"greedy": res.mean, "per_task": res.per_task(),
                      "demos_per_task": int(len(demos) // len(tasks)),
                      "parameters": int(sum(p.numel() for p in actor.parameters())),
                      "sft_steps": steps, "wall_s": round(time.perf_counter() - t0, 1)}
    return out


def fewshot_part(seed: int, progress) -> dict:
    """The few-shot start (FEW_SHOT_START): its greedy success under both decodings."""
    s = FEW_SHOT_START
    start = prepare_rl(SUITE, seed=seed, path=start_path(SUITE, seed, "fewshot"),
                       demos_per_task=s["demos_per_task"], K=s["K"],
                       warmup_steps=s["warmup_steps"], demos_used=s["demos_used"],
                       per_cluster=s["per_cluster"], progress=progress)
    out = {"settings": s, "sft_samples": int(start.warmup.data.batch_size[0]),
           "demos_trained_on": int(len(start.warmup.subset))}
    for name, tokens in (("baseline", None), ("extoken", "uniform")):
        actor = start.warmup.policies[name]
        for decoding in ("mean", "argmax"):
            actor.set_distribution(decoding=decoding)
            res = evaluate(actor, SUITE, tokens=tokens, split="eval", n_init_states=50,
                           seed=0, progress=False)
            out[f"{name}_{decoding}"] = {"success": res.mean, "per_task": res.per_task()}
        actor.set_distribution(decoding="mean")
    return out


def render(d: dict) -> str:
    lines = ["# Why GRPO stalls at the recipe's start (diagnosis)", "",
             f"Written by `{d['command']}` (source {d['source_fingerprint']}); spatial, the "
             "recipe's RL start of warm-up seed 0, the 500 held-out eval states.", ""]
    if "sharpness" in d:
        lines += ["## Gradient scale of the rollout distributions", "",
                  "Per action element, over 4,096 demo states: the bins' spread, and the mean "
                  "norm over the logits of each log-prob's gradient (Gaussian: std 0.1 "
                  "around the expected bin value; bins: the categorical itself).", "",
                  "| warm-up | bin std | top-bin prob | norm of d mu / d logits | Gaussian grad | bins grad | Gaussian / bins |",
                  "|---|---|---|---|---|---|---|"]
        for label, s in d["sharpness"].items():
            lines.append(f"| {label} | {s['bin_std']['mean']:.4f} | {s['top_bin_prob']['mean']:.3f} | "
                         f"{s['mean_jacobian_norm']['mean']:.4f} | "
                         f"{s['gaussian_logit_grad_norm']['mean']:.3f} | "
                         f"{s['bins_logit_grad_norm']['mean']:.3f} | {s['gaussian_over_bins']:.3f} |")
        lines.append("")
    if "success" in d:
        s = d["success"]
        lines += ["## Greedy and sampled success", "",
                  f"Greedy {s['greedy']['success']:.3f} (timeouts {s['greedy']['timeouts']:.3f}, "
                  f"mean length {s['greedy']['mean_length']:.1f}); sampled "
                  f"{s['sampled']['success']:.3f} (timeouts {s['sampled']['timeouts']:.3f}).", "",
                  "| task | greedy | sampled | greedy per executed mode (n) |", "|---|---|---|---|"]
        for task, g in s["greedy"]["per_task"].items():
            modes = ", ".join(f"{m} {v['success']:.2f} ({v['n']})" for m, v in
                              s["greedy"]["per_mode"][task].items() if v["n"])
            lines.append(f"| {task} | {g:.2f} | {s['sampled']['per_task'][task]:.2f} | {modes} |")
        lines.append("")
    if "stages" in d:
        lines += ["## Where stacking episodes fail", ""]
        for task, rows in d["stages"].items():
            lines += [f"**{task}**", "", stage_table(rows), "",
                      "Median first step of each stage: " + "; ".join(
                          f"{label}: " + ", ".join(f"{k} {v:.0f}" for k, v in
                                                   r["median_first_step"].items() if v is not None)
                          for label, r in rows.items()), ""]
    if "fewshot_start" in d:
        f = d["fewshot_start"]
        st = f["settings"]
        lines += ["## The few-shot start (`FEW_SHOT_START`)", "",
                  f"K={st['K']}, {st['per_cluster']} demos per cluster "
                  f"({f['demos_trained_on']} demos, {f['sft_samples']:,} chunk samples), "
                  f"{st['warmup_steps']:,} SFT steps; greedy success on the 500 eval states:",
                  "", "| policy | expected-value decoding (the recipe's) | per-bin argmax |",
                  "|---|---|---|",
                  f"| baseline (mode grpo) | {f['baseline_mean']['success']:.3f} | "
                  f"{f['baseline_argmax']['success']:.3f} |",
                  f"| token policy, uniform token | {f['extoken_mean']['success']:.3f} | "
                  f"{f['extoken_argmax']['success']:.3f} |", ""]
    if "capacity" in d:
        lines += ["## Can the policy represent stacking? (BC on the stacking tasks alone)", "",
                  "| BC | demos per task | parameters | SFT steps | greedy (100 eval states) |",
                  "|---|---|---|---|---|"]
        for label, c in d["capacity"].items():
            lines.append(f"| {label} | {c['demos_per_task']} | {c['parameters']:,} | "
                         f"{c['sft_steps']:,} | {c['greedy']:.3f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/rl_climb/diagnosis")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--contrast-steps", type=int, default=3000)
    parser.add_argument("--capacity", action="store_true")
    parser.add_argument("--capacity-steps", type=int, default=RECIPE_WARMUP_STEPS,
                        help="SFT steps of each capacity variant (all three alike)")
    parser.add_argument("--fewshot", action="store_true",
                        help="build the few-shot start (seed 0) and evaluate it")
    parser.add_argument("--redo", default="", help="comma-separated parts to rerun")
    parser.add_argument("--progress", default="lines")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    path = out / "diagnosis.json"
    d = json.loads(path.read_text()) if path.exists() else {}
    redo = set(filter(None, args.redo.split(",")))
    for part in redo:
        d.pop(part, None)
    def save():
        d.update(command=command_line(), source_fingerprint=source_fingerprint(),
                 versions=versions())
        atomic_write_json(path, {k: v for k, v in d.items() if not k.startswith("_")})
        text = render(d) + "\n"
        atomic_write(out / "diagnosis.md", lambda tmp: Path(tmp).write_text(text))

    todo = {"sharpness", "success", "stages"} | ({"capacity"} if args.capacity else set()) \
        | ({"fewshot_start"} if args.fewshot else set())
    if todo - set(d):
        start = prepare_rl(SUITE, seed=args.seed, path=start_path(SUITE, args.seed),
                           token_policy=False, progress=args.progress)
        actor = start.warmup.policies["baseline"]
    if "sharpness" not in d:
        data = chunk_dataset(start.demos, actor.chunk_size)
        contrast = make_warmup(start.demos, start.book, steps=args.contrast_steps, seed=args.seed,
                               instruction="task_id", demos_used="all", decoding="mean",
                               token_policy=False, progress=args.progress)
        d["sharpness"] = {f"recipe ({RECIPE_WARMUP_STEPS:,} SFT steps)": sharpness(actor, data),
                          f"contrast ({args.contrast_steps:,} SFT steps)":
                              sharpness(contrast.policies["baseline"], data)}
        save()
    if "success" not in d or "stages" not in d:
        results = success_part(actor, start.book, start.demos)
        d["success"] = {k: v for k, v in results.items() if not k.startswith("_")}
        d["stages"] = stages_part(results)
        save()
    if args.fewshot and "fewshot_start" not in d:
        d["fewshot_start"] = fewshot_part(args.seed, args.progress)
        save()
    if args.capacity and "capacity" not in d:
        small = make_demos(SUITE, 50, seed=args.seed, tasks=stacking_tasks(), progress=False)
        d["capacity"] = capacity_part(small, args.seed, args.capacity_steps, args.progress)
        save()
    # the page again (its layout may be newer); the JSON keeps the provenance of its numbers
    text = render(d) + "\n"
    atomic_write(out / "diagnosis.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    return d


if __name__ == "__main__":
    main()
