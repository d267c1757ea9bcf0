"""Demonstration datasets from the scripted multimodal experts.

A dataset is a memory-mapped TensorDict on disk plus a ``meta.json`` (layout in
docs/CONTRACTS.md), loaded lazily. Each demo keeps its expert's mode label as ground
truth, which is what token quality (NMI, purity) is measured against.

Command line::

    python -m torchrl_extoken.envs.demos --suite spatial --demos-per-task 50 --out data/demos/spatial
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from ..progress import progress_bar
from .experts import rollout_experts
from .layout import STATE_DIM, state_object
from .scene import OBJECTS
from .sim import ACTION_DIM
from .suites import get_suite, init_states

__all__ = ["DemoDataset", "demo_steps", "generate_demos", "load_demos", "main", "FORMAT_VERSION"]

FORMAT_VERSION = 1


class DemoDataset:
    """Expert demonstrations of one suite.

    Args:
        td: the demo TensorDict, batch ``[D]`` (see docs/CONTRACTS.md).
        meta: dataset metadata (suite, task names, instructions, mode names, ...).
        path: where it lives on disk, if it was saved.

    Example:
        >>> ds = generate_demos("spatial", demos_per_task=2, tasks=[0, 1], progress=False)
        >>> len(ds), ds.instruction(0)
        (4, 'pick up the red cube and place it on the plate')
    """

    def __init__(self, td: TensorDict, meta: dict, path: str | os.PathLike | None = None):
        self.td = td
        self.meta = meta
        self.path = None if path is None else Path(path)

    def __len__(self) -> int:
        return int(self.td.batch_size[0])

    @property
    def suite(self) -> str:
        return self.meta["suite"]

    def instruction(self, i: int) -> str:
        """The language instruction of demo ``i``."""
        return self.meta["instructions"][int(self.td["task_id"][i])]

    #: the ``"mode"`` of a demo whose behaviour mode nobody labelled (e.g. Meta-World's)
    UNKNOWN_MODE = -1

    def mode_name(self, i: int) -> str:
        """The expert mode name of demo ``i``; ``"unknown"`` for ``mode == -1``.

        Example:
            >>> from torchrl_extoken.envs import generate_demos
            >>> generate_demos("spatial", 1, tasks=[0], progress=False).mode_name(0) in (
            ...     "left", "right", "over")
            True
        """
        mode = int(self.td["mode"][i])
        if mode == self.UNKNOWN_MODE:
            return "unknown"
        return self.meta["mode_names"][int(self.td["task_id"][i])][mode]

    def task_indices(self, task_id: int) -> torch.Tensor:
        """Indices of the demos of one task."""
        return torch.nonzero(self.td["task_id"] == int(task_id)).squeeze(-1)

    def save(self, path: str | os.PathLike) -> DemoDataset:
        """Writes the dataset to ``path`` atomically (temp folder, then rename).

        Returns the dataset re-opened from disk (memory-mapped).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            self.td.memmap(tmp / "td", copy_existing=True)
            with open(tmp / "meta.json", "w") as f:
                json.dump(self.meta, f, indent=1)
            if path.exists():
                shutil.rmtree(path)
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return load_demos(path)


def load_demos(path: str | os.PathLike) -> DemoDataset:
    """Opens a dataset written by :func:`generate_demos` (memory-mapped, lazy).

    Args:
        path: the dataset folder.

    Raises:
        FileNotFoundError: if ``path`` holds no dataset.
        ValueError: if the dataset was written by an incompatible format version.

    Example:
        >>> import tempfile
        >>> ds = generate_demos("goal", demos_per_task=1, tasks=[0], progress=False,
        ...                     path=tempfile.mkdtemp() + "/goal")
        >>> load_demos(ds.path).meta["suite"]
        'goal'
    """
    path = Path(path)
    meta_file = path / "meta.json"
    if not meta_file.is_file() or not (path / "td").is_dir():
        raise FileNotFoundError(f"No demo dataset at {str(path)!r} (expected meta.json and td/).")
    with open(meta_file) as f:
        meta = json.load(f)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"Demo dataset at {str(path)!r} has format_version {meta.get('format_version')!r}; "
            f"this library reads version {FORMAT_VERSION}. Regenerate it."
        )
    return DemoDataset(TensorDict.load_memmap(path / "td"), meta, path)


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
            an offscreen GL backend, EGL or OSMesa, see :mod:`.rendering`; about 12 kB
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
