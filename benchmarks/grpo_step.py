"""Cost of one GRPO step: collection with the policy in the loop, the update, memory.

For each collection setup, at the same batch size B (sub-envs = rollouts per step):

* the bare env's env-steps/s (random chunks, no policy) on the same chunked env;
* one full RL step of :func:`~torchrl_extoken.training.train_grpo`'s machinery:
  collection of B whole episodes with the policy in the loop, then the MCAdvantage +
  ClipPPOLoss update (every group kept, so the update is as large as it gets);
* the ratio of collection env-steps/s to the bare env's;
* peak RSS of the setup's process (each setup runs in a fresh process; its worker
  processes' peak is added for the multi-process setups; Ray's actors are not this
  process's children, so for ``ray`` it is the trainer's alone).

The "single", "parallel" and "multisync" setups read the task id; "strings" is "single"
with the per-sub-env instruction strings a hashed-instruction policy needs. The
"extoken_*" setups run mode ``extoken`` (K=3, one selector token per rollout, planned in
this process by :class:`~torchrl_extoken.training.StepPlanner` and sent to the envs as a
:class:`~torchrl_extoken.transforms.ResetPlan`): their collection time includes the
plan's draw, and their update the selector's REINFORCE step.

Targets (issue): collection >= 60% of the bare env's env-steps/s, one RL step at
B = 512 <= 30 s on 2 cores, peak RSS < 4 GiB. Writes ``results/grpo_step.json`` and
``results/grpo_step.md``.

Usage::

    python benchmarks/grpo_step.py [--B 512] [--setups single,parallel,multisync,strings]
    # Ray against MultiSync in one run (the [ray] extra)
    python benchmarks/grpo_step.py --setups multisync,ray,extoken_multisync,extoken_ray \
        --out results/grpo_step_ray.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.modules import ExTokenActor, TokenSelector
from torchrl_extoken.objectives.grpo import make_grpo_buffer, make_grpo_loss
from torchrl_extoken.training import SelectorTrainer, StepPlanner, token_records
from torchrl_extoken.training.grpo import GRPOConfig, grpo_update
from torchrl_extoken.training.grpo_collection import make_grpo_collector, trajectory_summary
from torchrl_extoken.training.grpo_envs import make_grpo_env
from torchrl_extoken.transforms import ResetPlan
from torchrl_extoken.utils import atomic_write, atomic_write_json


def bare_env_steps_per_s(config: GRPOConfig, actor, seconds: float) -> float:
    """env-steps/s of the chunked training env stepping random chunks, no policy."""
    env = make_grpo_env(config, actor)
    env.set_seed(0)
    td = env.reset()
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        td = env.rand_action(td)
        out, td = env.step_and_maybe_reset(td)
        # env steps this decision executed: the step counter's increase (it restarts at 0
        # on reset and stops where an episode ends inside the chunk)
        steps += int((out["next", "env_steps"] - out["env_steps"]).sum())
    env.close()
    return steps / (time.perf_counter() - t0)


def rl_step(config: GRPOConfig, actor, selector=None) -> dict:
    """One collection + one update at ``config``'s budget; returns timings."""
    planner = plan = None
    if config.tokens is not None:
        planner = StepPlanner(config, num_tokens=actor.num_tokens, selector=selector)
        plan = ResetPlan(config.rollouts_per_step, share=True)
    collector, _ = make_grpo_collector(config, actor, plan=plan)

    def collect_one(step):
        if planner is not None:
            draw = planner.draw(step)
            plan.write(task=draw.task, init=draw.init, token=draw.token, log_prob=draw.log_prob)
        return next(it)

    try:
        it = iter(collector)
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.RANDOM):
            collect_one(0)  # warm-up yield: worker start-up and first allocations
            t0 = time.perf_counter()
            batch = collect_one(1).reshape(-1)
            collect = time.perf_counter() - t0
    finally:
        collector.shutdown()
        if plan is not None:
            plan.close()
    summary = trajectory_summary(batch)
    # all groups kept (no bounds): the largest update a step can have
    rb = make_grpo_buffer(config.group_size, batch.numel(), minibatch_size=config.minibatch_size,
                          keep_return_bounds=None)
    batch.set(("next", "reward"), torch.rand_like(batch["next", "reward"]))
    loss = make_grpo_loss(actor)
    params = list(actor.parameters())
    optim = torch.optim.Adam(params, lr=1e-5)
    t0 = time.perf_counter()
    rb.extend(batch)
    grpo_update(rb, loss, optim, params, config)  # the trainer's own update
    if selector is not None:
        trainer = SelectorTrainer(selector, update_every=1, num_tasks=10, baseline="state")
        trainer.add_records(token_records(batch, in_keys=[("observation", "state"),
                                                           "task_id"]))
        trainer.step(0)
    update = time.perf_counter() - t0
    env_steps = int(summary["env_steps"].sum())
    return {"collect_s": collect, "update_s": update, "step_s": collect + update,
            "env_steps": env_steps, "decisions": int(batch.numel()),
            "collect_env_steps_per_s": env_steps / collect}


def measure(name: str, B: int, seconds: float) -> dict:
    """Bare env and one RL step of setup ``name`` (run in its own process)."""
    setup = SETUPS[name]
    tokens = setup.get("tokens")
    actor = ExTokenActor(instruction=setup["instruction"], num_tasks=10, seed=0,
                         log_prob_level="element",
                         **({} if tokens is None else {"num_tokens": 3, "use_token": True}))
    selector = None if tokens is None else TokenSelector(num_tokens=3, instruction="task_id",
                                                         num_tasks=10, seed=0)
    config = GRPOConfig(rollouts_per_step=B, collector=setup["collector"], num_workers=2,
                        keep_return_bounds=None, tokens=tokens,
                        token_assignment="per_rollout" if tokens else "per_group")
    bare = bare_env_steps_per_s(dataclasses.replace(config, collector="single", tokens=None),
                                ExTokenActor(instruction=setup["instruction"], num_tasks=10,
                                             seed=0), seconds)
    step = rl_step(config, actor, selector)
    return {"setup": name, **setup, "B": B, "bare_env_steps_per_s": bare, **step,
            "vs_bare": step["collect_env_steps_per_s"] / bare, "peak_rss_gib": peak_rss_gib()}


def peak_rss_gib() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return (own + kids) / 2**20  # ru_maxrss is in KiB on Linux


SETUPS = {
    "single": dict(collector="single", instruction="task_id"),
    "strings": dict(collector="single", instruction="hash"),
    "parallel": dict(collector="parallel", instruction="task_id"),
    "multisync": dict(collector="multisync", instruction="task_id"),
    "extoken_single": dict(collector="single", instruction="task_id", tokens="selector"),
    "extoken_multisync": dict(collector="multisync", instruction="task_id", tokens="selector"),
    # needs the [ray] extra: a local Ray instance, 2 remote TorchRL collectors
    "ray": dict(collector="ray", instruction="task_id"),
    "extoken_ray": dict(collector="ray", instruction="task_id", tokens="selector"),
}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--B", type=int, default=512, help="rollouts per step")
    parser.add_argument("--setups", default="single,strings,parallel,multisync,"
                                            "extoken_single,extoken_multisync")
    parser.add_argument("--seconds", type=float, default=5.0, help="bare-env timing window")
    parser.add_argument("--out", default="results/grpo_step.json")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.one is not None:  # one setup in a fresh process: its own peak RSS
        print(json.dumps(measure(args.one, args.B, args.seconds)))
        return {}
    rows = []
    for name in args.setups.split(","):
        proc = subprocess.run([sys.executable, __file__, "--one", name, "--B", str(args.B),
                               "--seconds", str(args.seconds)], capture_output=True, text=True,
                              check=True)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    payload = {
        "rows": rows,
        "peak_rss_gib": max(r["peak_rss_gib"] for r in rows),
        "config": {k: v for k, v in dataclasses.asdict(GRPOConfig()).items()
                   if k in ("epochs", "minibatch_size", "log_prob_level", "group_size")},
        "targets": {"vs_bare": 0.6, "step_s_at_512": 30.0, "peak_rss_gib": 4.0},
        "machine": {"cores": os.cpu_count(), "platform": platform.platform(),
                    "torch": torch.__version__},
        "command": "python benchmarks/grpo_step.py " + " ".join(argv or []),
    }
    atomic_write_json(args.out, payload)
    md = format_table(payload)
    atomic_write(os.path.splitext(args.out)[0] + ".md",
                 lambda tmp: open(tmp, "w").write(md))
    print(md)
    return payload


def format_table(payload: dict) -> str:
    """The Markdown table of a payload written by :func:`main`."""
    lines = [f"One GRPO step, {payload['machine']['cores']} cores, torch "
             f"{payload['machine']['torch']}; peak RSS {payload['peak_rss_gib']:.2f} GiB "
             f"(target < {payload['targets']['peak_rss_gib']:.0f})", "",
             f"Update: {payload['config']['epochs']} epochs of "
             f"{payload['config']['minibatch_size']}-decision minibatches, every group kept.",
             "",
             "| setup | B | bare env-steps/s | collect env-steps/s | vs bare | collect s | "
             "update s | step s | peak RSS GiB |", "|---|---|---|---|---|---|---|---|---|"]
    for r in payload["rows"]:
        lines.append(f"| {r['setup']} | {r['B']} | {r['bare_env_steps_per_s']:,.0f} | "
                     f"{r['collect_env_steps_per_s']:,.0f} | {r['vs_bare']:.2f} | "
                     f"{r['collect_s']:.1f} | {r['update_s']:.1f} | {r['step_s']:.1f} | "
                     f"{r['peak_rss_gib']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
