"""One GRPO step's time on each device, split into collection and update.

For the CPU, and for CUDA when a GPU is there, one RL step of
:func:`~torchrl_extoken.training.train_grpo`'s own machinery at batch ``B``:

* **collect**: ``B`` whole episodes on the CPU envs, sampled by the collecting copy of
  the policy (:func:`~torchrl_extoken.training.device.collecting_policy`; the learner
  itself on the CPU);
* **update**: the MCAdvantage + ClipPPOLoss update on the learner's device
  (:func:`~torchrl_extoken.training.grpo.grpo_update`, every group kept, so the update is
  as large as a step's gets), the minibatches moved there one at a time;
* **sync**: the learner's weights into the collecting copy and every worker
  (:func:`~torchrl_extoken.training.device.sync_policy_weights`).

A warm-up yield comes first on each device (worker start-up, first allocations, CUDA's
context). Writes ``results/device/device.json`` and ``device.md``.

Usage::

    python benchmarks/device.py                # B=512, cpu and cuda where there
    python benchmarks/device.py --B 16 --out /tmp/device   # a smoke run
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.objectives.grpo import make_grpo_buffer, make_grpo_loss
from torchrl_extoken.recipes import command_line, source_fingerprint, versions, write_results
from torchrl_extoken.training.device import (
    collecting_policy,
    place_learner,
    sync_policy_weights,
)
from torchrl_extoken.training.grpo import GRPOConfig, grpo_update, make_policy_optimizer
from torchrl_extoken.training.grpo_collection import make_grpo_collector, seed_step
from torchrl_extoken.training.run_common import configure_actor


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def device_step(config: GRPOConfig, actor=None) -> dict:
    """One collection, update and weight sync at ``config`` (its ``device``); timings in s.

    Args:
        config (GRPOConfig): the step's settings.
        actor (optional): the policy; default: the default ``ExTokenActor`` (task ids).

    Example:
        >>> device_step(GRPOConfig(rollouts_per_step=16, collector="single"))  # doctest: +SKIP
    """
    if actor is None:
        actor = ExTokenActor(instruction="task_id", num_tasks=config.env.num_tasks, seed=0)
    configure_actor(actor, config)
    device = place_learner(config.device, actor)
    collecting = collecting_policy(actor, device)
    collector, _ = make_grpo_collector(config, collecting)
    loss = make_grpo_loss(actor, clip_epsilon=tuple(config.clip_epsilon))
    optim = make_policy_optimizer(actor, config)
    params = [p for p in actor.parameters() if p.requires_grad]
    try:
        iterator = iter(collector)
        with set_exploration_type(ExplorationType.RANDOM):
            for step in range(2):  # the first yield warms up
                seed_step(collector, config, step)
                t0 = time.perf_counter()
                batch = next(iterator).reshape(-1)
                collect = time.perf_counter() - t0
        # random rewards, no bounds: every group is kept
        batch.set(("next", "reward"), torch.rand_like(batch["next", "reward"]))
        rb = make_grpo_buffer(config.group_size, batch.numel(),
                              minibatch_size=config.minibatch_size, keep_return_bounds=None)
        rb.extend(batch)
        _synchronize(device)
        t0 = time.perf_counter()
        grpo_update(rb, loss, optim, params, config)
        _synchronize(device)
        update = time.perf_counter() - t0
        t0 = time.perf_counter()
        sync_policy_weights(collector, actor, collecting)
        sync = time.perf_counter() - t0
    finally:
        collector.shutdown()
    return {"device": str(device), "collect_s": collect, "update_s": update, "sync_s": sync,
            "step_s": collect + update + sync, "decisions": int(batch.numel())}


def format_table(payload: dict) -> str:
    """Markdown: one row per device, the step's time split into its parts."""
    c = payload["config"]
    lines = [f"One GRPO step at B={c['B']} (G={c['G']}, collector {c['collector']}, "
             f"{c['epochs']} epochs of minibatch {c['minibatch_size']}); envs and "
             "collection on the CPU, the update on the device.", "",
             "| device | collect (s) | update (s) | weight sync (s) | step (s) | decisions |",
             "|---|---:|---:|---:|---:|---:|"]
    for row in payload["rows"]:
        lines.append(f"| {row['device']} | {row['collect_s']:.2f} | {row['update_s']:.2f} | "
                     f"{row['sync_s']:.3f} | {row['step_s']:.2f} | {row['decisions']} |")
    if not payload["cuda"]:
        lines += ["", "CUDA: no GPU on this machine; the row is filled in where one ran it."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--B", type=int, default=512, help="rollouts per step")
    parser.add_argument("--G", type=int, default=8, help="group size")
    parser.add_argument("--collector", default="auto", help="GRPOConfig.collector")
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--devices", default=None,
                        help="comma-separated (default: cpu, and cuda when it is there)")
    parser.add_argument("--out", default="results/device")
    args = parser.parse_args(argv)
    cuda = torch.cuda.is_available()
    devices = args.devices.split(",") if args.devices else ["cpu"] + ["cuda"] * cuda
    rows = []
    for device in devices:
        config = GRPOConfig(rollouts_per_step=args.B, group_size=args.G,
                            collector=args.collector, num_workers=args.num_workers,
                            device=device, progress=False).validate()
        rows.append(device_step(config))
        print(rows[-1], flush=True)
    config = GRPOConfig(rollouts_per_step=args.B, group_size=args.G, collector=args.collector,
                        num_workers=args.num_workers)
    payload = {"config": {"B": args.B, "G": args.G, "collector": config.resolved_collector,
                          "num_workers": args.num_workers, "epochs": config.epochs,
                          "minibatch_size": config.minibatch_size},
               "cuda": cuda, "gpu": torch.cuda.get_device_name(0) if cuda else None,
               "rows": rows, "versions": versions(), "command": command_line(),
               "fingerprint": source_fingerprint()}
    write_results(args.out, "device", payload, table=format_table(payload))
    print(format_table(payload))
    return payload


if __name__ == "__main__":
    main()
