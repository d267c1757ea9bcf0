"""LIBERO's own demo files through the pipeline: HDF5 -> tokens -> warm-up -> GRPO on real LIBERO.

    pip install -e ".[libero,hdf5]"
    python examples/libero_demo_files.py --demo-dir /data/libero/libero_spatial --tasks 0,1

LIBERO ships its demos as robomimic-layout HDF5 files, one per task
(``<task name>_demo.hdf5``: ``data/demo_<i>/`` with ``actions``, ``obs/<key>`` and the
MuJoCo sim ``states`` of every step). Their ``obs`` hold proprioception only (and the
end-effector orientation as axis-angle, where the env reports a quaternion), while
:class:`~torchrl_extoken.envs.RealLiberoEnv`'s state has the objects too. This example
takes the replay route: each demo's recorded sim ``states`` are restored in the task's
scene (``env.replay_states``), so the demos hold the env's own ``("observation",
"state")``, objects included, and warm-up and RL see the same entries. (The other route,
proprioception only, is ``RealLiberoEnv(object_state=False)`` with ``state_keys`` naming
the ``obs`` keys; docs/GUIDE.md.)

Stages, top to bottom:

1. the demo files of ``--tasks``, replayed into the env's state;
2. exploration tokens, K per task, fitted on those states (NMI against the files' ``mode``
   attributes where they carry one);
3. the recipe's start (``prepare_rl``): token-conditioned SFT, the no-token baseline, the
   selector;
4. GRPO per ``--modes`` entry on :func:`~torchrl_extoken.envs.libero_env_spec` (train
   split: bundled init states 0-24 of each task), greedy success on the eval split
   (25-49) before and after.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from torchrl_extoken.envs import RealLiberoEnv, demos_from_hdf5, libero_env_spec
from torchrl_extoken.recipes import (
    parse_args_into,
    prepare_rl,
    run_config,
    run_mode,
    write_results,
)
from torchrl_extoken.tokens import cluster_quality
from torchrl_extoken.training import format_config


@dataclasses.dataclass
class Args:
    demo_dir: str = "data/libero/libero_spatial"
    """folder of LIBERO's demo files, one ``<task name>_demo.hdf5`` per task"""
    suite: str = "libero_spatial"
    """the LIBERO suite the files were recorded in"""
    tasks: str = "0,1"
    """comma-separated task ids of the suite"""
    seed: int = 0
    num_tokens: int = 3
    """K, exploration tokens per task"""
    warmup_steps: int = 3000
    """SFT steps per policy"""
    selector_warmup_steps: int = 300
    modes: str = "grpo,extoken"
    """comma-separated RL modes: grpo, uniform, extoken"""
    budget: int = 16
    """B, rollouts per RL step: one LIBERO simulation each (about 0.8 GB)"""
    group_size: int = 4
    """G, rollouts per GRPO group (from one init state)"""
    rl_steps: int = 10
    max_steps: int = 220
    """episode length in env steps (LIBERO-Spatial's evaluation horizon: 220)"""
    eval_init_states: int = 4
    """eval-split init states per task for the before/after success (at most 25; the
    evaluation runs one simulation per episode, tasks x this many at once)"""
    out: str = "runs/libero_demo_files"


def demo_files(demo_dir: Path, task_names: list[str], tasks: list[int]) -> list[Path]:
    """Each task's ``<name>_demo.hdf5`` under ``demo_dir``, with a clear error when missing."""
    files = [demo_dir / f"{task_names[t]}_demo.hdf5" for t in tasks]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"no LIBERO demo file for tasks {tasks} under {demo_dir}: "
                                f"missing {missing}.")
    return files


def main(argv=None) -> dict:
    args, progress = parse_args_into(Args, argv, description=__doc__.split("\n\n")[0],
                                     progress_flag=True)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [int(t) for t in args.tasks.split(",")]
    spec = libero_env_spec(args.suite, max_steps=args.max_steps)
    report: dict = {"args": dataclasses.asdict(args), "tasks": [spec.task_names[t] for t in tasks],
                    "seconds": {}}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        report["seconds"][stage] = round(time.perf_counter() - clock, 1)
        clock = time.perf_counter()

    # 1. the files, replayed into the env's own state (objects included) ---------------
    replayer = RealLiberoEnv(args.suite, 1, tasks=tasks)
    demos = demos_from_hdf5(demo_files(Path(args.demo_dir), list(spec.task_names), tasks),
                            replayer.state_layout, replay=replayer.replay_states,
                            task_ids=tasks, task_names=spec.task_names,
                            instructions=spec.instructions, name=spec.name, path=out / "demos")
    replayer.close()
    print(f"\n## {len(demos)} demos of tasks {tasks}, replayed into a "
          f"{demos.td['steps', 'observation', 'state'].shape[-1]}-entry state")
    lap("demos")

    # 2./3. tokens and the recipe's start: token SFT, the no-token baseline, the selector
    modes = args.modes.split(",")
    start = prepare_rl(spec, demos=demos, tasks=tasks, K=args.num_tokens,
                       warmup_steps=args.warmup_steps,
                       selector_warmup_steps=args.selector_warmup_steps, seed=args.seed,
                       baseline="grpo" in modes, token_policy=modes != ["grpo"],
                       path=out / "start", progress=progress)
    if (demos.td["mode"] >= 0).any():
        report["token_quality"] = cluster_quality(start.book, demos)
        print(f"tokens against the files' modes: {report['token_quality']}")
    lap("start")

    # 4. GRPO per mode; train_grpo's own greedy evaluations on the eval split, at step 0
    # and at the end, are the before and after
    report["success"] = {}
    for mode in modes:
        # one collecting process: RealLiberoEnv steps its simulations one after another,
        # and each worker of a multi-process collector would build its own (7 s, ~0.8 GB)
        config = run_config(mode, ["selector"], suite=spec, tasks=tasks, steps=args.rl_steps,
                            collector="single", rollouts_per_step=args.budget,
                            group_size=args.group_size, eval_every=0,
                            eval_init_states=args.eval_init_states, seed=args.seed,
                            # one simulation per sub-env: evaluate as many at once as RL collects
                            eval_num_envs=args.budget,
                            progress=progress, out=str(out / f"grpo_{mode}"))
        if mode == modes[0]:
            print(f"\n## GRPO config (mode {mode})\n" + format_config(config))
        result, _, _ = run_mode(mode, start.warmup, config, selector=start.selector)
        before, after = result.evals[0]["success"], result.evals[-1]["success"]
        report["success"][mode] = {"warm-up": before, "after RL": after}
        print(f"- {mode}: greedy success {before:.3f} -> {after:.3f} "
              f"({args.eval_init_states} eval init states per task)")
        lap(f"grpo_{mode}")
    write_results(out, "summary", report)
    print(f"\nwrote {out / 'summary.json'}; seconds per stage: {report['seconds']}")
    return report


if __name__ == "__main__":
    main()
