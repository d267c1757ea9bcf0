"""Env throughput: raw MuJoCo vs the batched TorchRL env vs ParallelEnv of batched envs.

Measures env-steps/s (one env step = ``frame_skip`` MuJoCo steps) with random actions:

* a raw ``mujoco.mj_step`` loop on the same scene (one MjData, no Python per sub-step);
* :class:`~torchrl_extoken.envs.LiberoLikeEnv` (:func:`~torchrl_extoken.recipes.make_env`) at N = 1, 16, 64 and 256, with the
  instruction strings (the default) and without them (``instruction_key=None``);
* ``ParallelEnv(2)`` of batched envs at N = 64 and 256 per worker, with TorchRL's
  default shared buffers and with ``use_buffers=False``.

Targets (from the issue): batched N >= 16 reaches >= 70% of the raw loop, and
``ParallelEnv(2)`` reaches >= 1.4x a single process. Writes ``results/env_throughput.json``.

Usage::

    python benchmarks/env_throughput.py [--seconds 3] [--out results/env_throughput.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np
import tensordict
import torch
import torchrl

from torchrl_extoken.envs import get_suite, init_states
from torchrl_extoken.envs.suite.layout import apply_layout
from torchrl_extoken.envs.suite.scene import (
    SceneConfig,
    SceneIndex,
    build_model,
)
from torchrl_extoken.envs.suite.sim import set_control
from torchrl_extoken.recipes import make_env, versions, write_results


def raw_loop(seconds: float) -> float:
    """env-steps/s of a bare ``mj_step`` loop with random controls on one task's scene."""
    config = SceneConfig()
    model = build_model(config)
    data = mujoco.MjData(model)
    index = SceneIndex(model)
    apply_layout(model, data, index, init_states("spatial", 0)[0][0])
    rng = np.random.default_rng(0)
    # the env's control law on one MjData, so both runs simulate the same motions and
    # contacts; only the batching and TorchRL layers differ
    actions = rng.uniform(-1, 1, (64, 4))
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        set_control(data, index.ee_site, actions[steps % len(actions)])
        mujoco.mj_step(model, data, nstep=config.frame_skip)
        steps += 1
    return steps / (time.perf_counter() - t0)


def _random_actions(batch, n_batches, generator):
    return [torch.rand(*batch, 4, generator=generator) * 2 - 1 for _ in range(n_batches)]


def torchrl_env(env, seconds: float) -> float:
    """env-steps/s of ``env`` (any batch shape) under ``step_and_maybe_reset``."""
    env.set_seed(0)
    td = env.reset()
    actions = _random_actions(env.batch_size, 64, torch.Generator().manual_seed(0))
    n_sub = env.batch_size.numel()
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        td.set("action", actions[steps % len(actions)])
        _, td = env.step_and_maybe_reset(td)
        steps += 1
    return steps * n_sub / (time.perf_counter() - t0)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--out", default="results/env_throughput.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = {}
    rows["raw mj_step loop"] = raw_loop(args.seconds)
    # "strings": the default env, which also emits the language_instruction strings;
    # "ids": instruction_key=None, the instruction left to the task id (docs/GUIDE.md,
    # "Design notes")
    configs = {"strings": {}, "ids": {"instruction_key": None}}
    for tag, kwargs in configs.items():
        for n in (1, 16, 64, 256):
            env = make_env("spatial", n, **kwargs)
            rows[f"LiberoLikeEnv N={n} [{tag}]"] = torchrl_env(env, args.seconds)
            env.close()

    # TorchRL's ParallelEnv parent (0.14 and 0.15) spin-polls shared-memory flags while
    # workers step (use_buffers=True, the default), so with W workers it wants W + 1 cores. With
    # use_buffers=False it blocks on the pipes and leaves the cores to the workers. Its
    # per-step cost in the parent is amortised by a larger batch per worker.
    for tag, kwargs in configs.items():
        for n in (64, 256):
            for use_buffers in (True, False):
                penv = make_env("spatial", 2 * n, num_workers=2,
                                parallel_kwargs={"use_buffers": use_buffers}, **kwargs)
                name = f"ParallelEnv(2, use_buffers={use_buffers}) x N={n} [{tag}]"
                rows[name] = torchrl_env(penv, args.seconds)
                penv.close()

    raw = rows["raw mj_step loop"]
    print(f"{'setup':52s} {'env-steps/s':>12s} {'vs raw':>8s}")
    for name, value in rows.items():
        print(f"{name:52s} {value:12.0f} {value / raw:8.2f}")
    checks, targets = {}, {}
    for tag in configs:
        for n in (16, 64, 256):
            checks[f"batched_N{n}_vs_raw [{tag}]"] = rows[f"LiberoLikeEnv N={n} [{tag}]"] / raw
            targets[f"batched_N{n}_vs_raw [{tag}]"] = 0.70
        for n in (64, 256):
            single = rows[f"LiberoLikeEnv N={n} [{tag}]"]
            for use_buffers in (True, False):
                name = f"ParallelEnv(2, use_buffers={use_buffers}) x N={n} [{tag}]"
                key = f"parallel2_vs_single N={n} use_buffers={use_buffers} [{tag}]"
                checks[key] = rows[name] / single
                targets[key] = 1.4
    for k, v in checks.items():
        status = "ok" if v >= targets[k] else "BELOW TARGET"
        print(f"{k:52s} {v:6.2f}  (target >= {targets[k]:.2f})  {status}")
    result = {
        "env_steps_per_s": rows,
        "ratios": checks,
        "targets": targets,
        "versions": versions(),
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "seconds_per_setup": args.seconds,
        "load_average_after": os.getloadavg(),
        "suite": get_suite("spatial").name,
    }
    lines = [f"mujoco {mujoco.__version__}, torchrl {torchrl.__version__}, tensordict "
             f"{tensordict.__version__}, {os.cpu_count()} cores, {args.seconds:g} s per setup, "
             f"load average after the run {os.getloadavg()[0]:.2f}", "",
             "| setup | env-steps/s | vs raw |", "|---|---|---|"]
    lines += [f"| {name} | {value:.0f} | {value / raw:.2f} |" for name, value in rows.items()]
    lines += ["", "| check | value | target | |", "|---|---|---|---|"]
    lines += [f"| {k} | {v:.2f} | {targets[k]:.2f} | {'ok' if v >= targets[k] else 'below'} |"
              for k, v in checks.items()]
    out = Path(args.out)
    paths = write_results(out.parent, out.stem, result, table="\n".join(lines) + "\n")
    print(f"wrote {paths['json']} and {paths['md']}")
    return result


if __name__ == "__main__":
    main()
