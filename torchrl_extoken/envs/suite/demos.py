"""Demo generation: the embedded suite's scripted multimodal experts write a :class:`~..dataset.DemoDataset`.

Each demo keeps its expert's mode label as ground truth, which is what token quality
(NMI, purity) is measured against.

Command line::

    python -m torchrl_extoken.envs.suite.demos --suite spatial --demos-per-task 50 --out data/demos/spatial
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from tensordict import TensorDict

from ...progress import progress_bar
from ..dataset import FORMAT_VERSION, DemoDataset
from .experts import rollout_experts
from .layout import STATE_DIM, state_object
from .scene import OBJECTS
from .sim import ACTION_DIM
from .suites import get_suite, init_states

__all__ = ["demo_steps", "generate_demos", "main", "format_success_table"]


def demo_steps(states: torch.Tensor, length: torch.Tensor) -> TensorDict:
    """The per-step entries of the demo layout (docs/CONTRACTS.md) from recorded states.

    Demos and evaluation rollouts share this layout, so trajectory encoders embed both
    the same way.

    Args:
        states: ``[n, T, STATE_DIM]`` state vectors.
        length: ``[n]`` actions taken per trajectory; observation ``t`` is valid iff
            ``t <= length``.

    Returns:
        a TensorDict, batch ``[n, T]``: ``("observation", "state")``, ``"ee_pos"``,
        ``"gripper"``, ``"object_pos"`` ``[n, T, n_objects, 3]`` and ``"mask"``.

    Example:
        >>> demo_steps(torch.zeros(2, 5, STATE_DIM), torch.tensor([4, 1]))["mask"].sum(-1).tolist()
        [5, 2]
    """
    n, t1 = states.shape[:2]
    return TensorDict(
        {
            ("observation", "state"): states,
            "ee_pos": states[..., 0:3].clone(),
            "gripper": states[..., 3:4].clone(),
            "object_pos": torch.stack([state_object(states, o) for o in OBJECTS], dim=-2),
            "mask": torch.arange(t1)[None, :] <= length[:, None],
        },
        batch_size=[n, t1],
    )


def generate_demos(
    suite: str,
    demos_per_task: int = 50,
    *,
    seed: int = 0,
    path: str | os.PathLike | None = None,
    tasks: list[int] | None = None,
    noise: float = 0.05,
    render: bool = False,
    progress: bool = True,
    modes: str = "sample",
) -> DemoDataset:
    """Generates expert demos for a suite, with modes among the feasible ones.

    With ``modes="sample"`` (default), demo ``j`` of a task starts from train init state
    ``j % 50`` and its mode is drawn uniformly among the modes feasible from that state:
    each init state shows one mode, so a policy can read the mode off the state. With
    ``modes="all"``, the expert runs *every* feasible mode from each init state in turn
    (init state 0's modes, then init state 1's, ...) until the task has
    ``demos_per_task`` demos: the same state shows several modes, and only the token
    tells them apart. Evaluation init states are never used.

    Args:
        suite: suite name.
        demos_per_task: D, demos per task (LIBERO ships 50).
        seed: seeds the mode draws and the expert noise.
        path: if given, the dataset is written there atomically and returned
            memory-mapped.
        tasks: task ids or names to include (default: all).
        noise: expert action noise (std).
        render: also store 64x64 ``("observation", "image")`` frames (needs
            an offscreen GL backend, EGL or OSMesa, see :mod:`..rendering`; about 12 kB
            per step).
        progress: a bar at a terminal, log lines elsewhere (``"lines"``: always, ``False``: none).
        modes: ``"sample"`` (one random feasible mode per init state) or ``"all"``
            (every feasible mode of each init state, see above).

    Returns:
        The :class:`DemoDataset`.

    Example:
        >>> ds = generate_demos("object", demos_per_task=3, tasks=[0], progress=False)
        >>> bool(ds.td["success"].all())
        True
        >>> ds = generate_demos("spatial", demos_per_task=4, tasks=[0], modes="all", progress=False)
        >>> ds.td["init_id"].tolist()[:2], len(set(ds.td["mode"][:2].tolist()))
        ([0, 0], 2)
    """
    if modes not in ("sample", "all"):
        raise ValueError(f"Unknown modes {modes!r}; expected one of ('sample', 'all').")
    if demos_per_task < 1:
        raise ValueError(f"demos_per_task must be >= 1, got {demos_per_task}.")
    s = get_suite(suite)
    task_ids = (list(range(len(s.tasks))) if tasks is None
                else [s.resolve_task(t) for t in tasks])
    rng = np.random.default_rng(seed)
    parts = []
    for task_id in progress_bar(task_ids, desc=f"demos[{suite}]", progress=progress):
        task = s.tasks[task_id]
        layouts, variants = init_states(suite, task_id, "train")
        if modes == "sample":
            inits = np.arange(demos_per_task) % len(layouts)
            mode_ids = np.array([
                rng.choice(np.flatnonzero(task.feasible_modes(layouts[i], variants[i])))
                for i in inits
            ])
        else:
            pairs = [(i, m) for i in range(len(layouts))
                     for m in np.flatnonzero(task.feasible_modes(layouts[i], variants[i]))]
            pairs = [pairs[j % len(pairs)] for j in range(demos_per_task)]
            inits = np.array([p[0] for p in pairs])
            mode_ids = np.array([p[1] for p in pairs])
        rollout = rollout_experts(
            suite, task_id, inits, mode_ids, noise=noise, rng=rng, render=render
        )
        states, actions, images = rollout["states"], rollout["actions"], rollout["images"]
        length, success = rollout["length"], rollout["success"]
        frames = [task.frame(layouts[i]) for i in inits]
        parts.append(dict(
            task_id=np.full(len(inits), task_id), init_id=inits, mode=mode_ids, success=success,
            length=length, frame_origin=np.stack([f[0] for f in frames]),
            frame_yaw=np.array([f[1] for f in frames]), states=states, actions=actions,
            images=images,
        ))
    cat = {k: (np.concatenate([p[k] for p in parts]) if parts[0][k] is not None else None)
           for k in parts[0]}
    n, t1 = cat["states"].shape[:2]
    steps = demo_steps(torch.as_tensor(cat["states"], dtype=torch.float32),
                       torch.as_tensor(cat["length"]))
    steps["action"] = torch.as_tensor(cat["actions"], dtype=torch.float32)
    if render:
        steps["observation", "image"] = torch.as_tensor(cat["images"])
    td = TensorDict(
        {
            "task_id": torch.as_tensor(cat["task_id"], dtype=torch.int64),
            "init_id": torch.as_tensor(cat["init_id"], dtype=torch.int64),
            "mode": torch.as_tensor(cat["mode"], dtype=torch.int64),
            "success": torch.as_tensor(cat["success"]),
            "length": torch.as_tensor(cat["length"], dtype=torch.int64),
            "frame_origin": torch.as_tensor(cat["frame_origin"], dtype=torch.float32),
            "frame_yaw": torch.as_tensor(cat["frame_yaw"], dtype=torch.float32),
            "steps": steps,
        },
        batch_size=[n],
    )
    meta = {
        "format_version": FORMAT_VERSION,
        "suite": suite,
        "task_names": s.task_names,
        "instructions": s.instructions,
        "mode_names": [list(t.modes) for t in s.tasks],
        "state_dim": STATE_DIM,
        "action_dim": ACTION_DIM,
        "max_steps": s.max_steps,
        "demos_per_task": demos_per_task,
        "tasks": task_ids,
        "seed": seed,
        "noise": noise,
        "render": render,
        "modes": modes,
    }
    ds = DemoDataset(td, meta)
    return ds.save(path) if path is not None else ds


def main(argv=None) -> None:
    """CLI: generate a demo dataset and print expert success per task and mode."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="dataset folder (default: data/demos/SUITE)")
    parser.add_argument("--render", action="store_true")
    args = parser.parse_args(argv)
    out = args.out or os.path.join("data", "demos", args.suite)
    t0 = time.perf_counter()
    ds = generate_demos(args.suite, args.demos_per_task, seed=args.seed, path=out,
                        render=args.render)
    print(f"wrote {len(ds)} demos to {out} in {time.perf_counter() - t0:.1f}s")
    print(format_success_table(ds))


def format_success_table(ds: DemoDataset) -> str:
    """Expert success per task and mode of a dataset, as a Markdown table.

    Example:
        >>> print(format_success_table(generate_demos("spatial", 2, tasks=[0], progress=False)))  # doctest: +ELLIPSIS
        | task | ...
    """
    rows = ["| task | mode | demos | success | mean length |", "|---|---|---|---|---|"]
    task_id, mode = ds.td["task_id"], ds.td["mode"]
    success, length = ds.td["success"], ds.td["length"]
    for t in sorted(set(task_id.tolist())):
        for m, name in enumerate(ds.meta["mode_names"][t]):
            sel = (task_id == t) & (mode == m)
            if sel.any():
                rows.append(
                    f"| {ds.meta['task_names'][t]} | {name} | {int(sel.sum())} | "
                    f"{success[sel].float().mean():.2f} | {length[sel].float().mean():.0f} |"
                )
    return "\n".join(rows)


if __name__ == "__main__":
    main()
