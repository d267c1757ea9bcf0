"""Demos written in the layouts users' tools read: robomimic / LIBERO HDF5 and LeRobot.

The inverse of :mod:`.demo_files`: a :class:`~.dataset.DemoDataset` (the embedded experts',
or any other) out as LIBERO's one-file-per-task HDF5 or a LeRobot v3.0 dataset folder,
so that demos recorded here feed another pipeline, and so that the readers can be checked
on a round trip (:func:`~.demo_files.demos_from_hdf5` of :func:`demos_to_hdf5` gives the
same demos and the same tokens). Every file is written to a temporary name and renamed
into place.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..utils import atomic_write
from .dataset import DemoDataset
from .demo_file_checks import require_extra

__all__ = ["demos_to_hdf5", "demos_to_lerobot"]


def _episodes(demos: DemoDataset) -> list[dict]:
    """Per demo: task, mode, success, states ``[T + 1, S]`` and actions ``[T, A]``."""
    td, out = demos.td, []
    for i in range(len(demos)):
        n = int(td["length"][i])
        out.append({"task": int(td["task_id"][i]), "mode": int(td["mode"][i]),
                    "success": bool(td["success"][i]),
                    "states": td["steps", "observation", "state"][i, : n + 1].numpy(),
                    "actions": td["steps", "action"][i, :n].numpy()})
    return out


def _task_text(demos: DemoDataset, task: int, key: str) -> str:
    names = demos.meta.get(key) or []
    return str(names[task]) if task < len(names) else f"task_{task}"


def demos_to_hdf5(
    demos: DemoDataset,
    folder: str | os.PathLike,
    *,
    obs_keys: Mapping[str, slice] | None = None,
    next_obs: bool = False,
) -> list[Path]:
    """Writes ``demos`` as one robomimic / LIBERO-layout HDF5 file per task.

    Each file, ``<task name>_demo.hdf5``, holds ``data/demo_<i>`` with ``actions``,
    ``obs/<key>`` for each of ``obs_keys`` (a column range of the state), ``rewards`` and
    ``dones`` (1 on the last step of a successful demo) and the demo's ``mode`` attribute;
    ``data`` carries ``problem_info`` (the instruction) and ``env_args`` as JSON. With
    ``next_obs=False`` (LIBERO's layout) the observations and actions have one row per
    state, the last action zero; with ``next_obs=True`` (robomimic's) ``obs`` and
    ``next_obs`` have one row per action.

    Args:
        demos (DemoDataset): the demos.
        folder (path): where the files go (created if missing).

    Keyword Args:
        obs_keys (mapping, optional): observation key -> columns of the state; default:
            the whole state as ``obs/state``.
        next_obs (bool): robomimic's ``next_obs`` layout. Defaults to ``False``.

    Returns:
        the files, one per task id present, in task order.

    Raises:
        ImportError: without h5py (extra ``[hdf5]``).

    Example:
        >>> import tempfile
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("spatial", 2, tasks=[0], progress=False)
        >>> [f.name for f in demos_to_hdf5(ds, tempfile.mkdtemp())]
        ['red_cube_to_plate_demo.hdf5']
    """
    h5py = require_extra("h5py", "hdf5", "demos_to_hdf5")
    keys = dict(obs_keys or {"state": slice(None)})
    folder = Path(folder)
    episodes = _episodes(demos)
    files = []
    for task in sorted({e["task"] for e in episodes}):
        name = re.sub(r"[^\w.-]+", "_", _task_text(demos, task, "task_names"))
        mine = [e for e in episodes if e["task"] == task]

        def write(tmp, mine=mine, task=task):
            with h5py.File(tmp, "w") as f:
                data = f.create_group("data")
                data.attrs["problem_info"] = json.dumps(
                    {"problem_name": str(demos.meta.get("suite", "")),
                     "language_instruction": _task_text(demos, task, "instructions")})
                data.attrs["env_args"] = json.dumps({"env_name": str(demos.meta.get("suite", ""))})
                for i, ep in enumerate(mine):
                    demo = data.create_group(f"demo_{i}")
                    s, a = ep["states"], ep["actions"]
                    if next_obs:
                        obs = s[:-1]
                        for key, cols in keys.items():
                            demo[f"next_obs/{key}"] = s[1:, cols]
                    else:
                        obs, a = s, np.concatenate([a, np.zeros_like(a[:1])])
                    for key, cols in keys.items():
                        demo[f"obs/{key}"] = obs[:, cols]
                    demo["actions"] = a
                    rewards = np.zeros(len(a), np.uint8)
                    rewards[-1] = ep["success"]
                    demo["rewards"], demo["dones"] = rewards, rewards
                    demo.attrs["mode"] = ep["mode"]
                    demo.attrs["num_samples"] = len(a)
                data.attrs["num_demos"] = len(mine)

        files.append(atomic_write(folder / f"{name}_demo.hdf5", write))
    return files


def demos_to_lerobot(demos: DemoDataset, root: str | os.PathLike, *, files: int = 1,
                     fps: int = 20) -> Path:
    """Writes ``demos`` as a LeRobot v3.0 dataset folder (state and action, no videos).

    ``meta/info.json`` (codebase ``v3.0``, the features ``observation.state`` and
    ``action``), ``meta/tasks.parquet`` (the task strings, indexed as LeRobot writes them)
    and the frames in ``data/chunk-000/file-<i>.parquet``: ``episode_index``,
    ``frame_index``, ``index``, ``timestamp``, ``task_index`` and a ``mode`` column. An
    episode has one frame per state; the last frame's action is zero (the file holds no
    state after it).

    Args:
        demos (DemoDataset): the demos.
        root (path): the dataset folder (created; files in it are replaced).

    Keyword Args:
        files (int): parquet files the frames are split over. Defaults to ``1``.
        fps (int): frames per second, for the timestamps. Defaults to ``20``.

    Returns:
        ``root``.

    Raises:
        ImportError: without pyarrow (extra ``[lerobot]``).

    Example:
        >>> import tempfile
        >>> from torchrl_extoken.envs import generate_demos
        >>> ds = generate_demos("spatial", 2, tasks=[0], progress=False)
        >>> sorted(p.name for p in demos_to_lerobot(ds, tempfile.mkdtemp()).iterdir())
        ['data', 'meta']
    """
    pa = require_extra("pyarrow", "lerobot", "demos_to_lerobot")
    pq = require_extra("pyarrow.parquet", "lerobot", "demos_to_lerobot")
    root = Path(root)
    episodes = _episodes(demos)
    tasks = sorted({e["task"] for e in episodes})
    S, A = episodes[0]["states"].shape[1], episodes[0]["actions"].shape[1]
    features = {"observation.state": {"dtype": "float32", "shape": [S], "names": None},
                "action": {"dtype": "float32", "shape": [A], "names": None}}
    info = {"codebase_version": "v3.0", "fps": int(fps), "total_episodes": len(episodes),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "features": features}
    atomic_write(root / "meta" / "info.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(info, indent=2)))
    task_table = pa.table({"task_index": tasks,
                           "__index_level_0__": [_task_text(demos, t, "instructions")
                                                 for t in tasks]})
    atomic_write(root / "meta" / "tasks.parquet", lambda tmp: pq.write_table(task_table, tmp))
    rows = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",
                            "episode_index", "index", "task_index", "mode")}
    for e, ep in enumerate(episodes):
        actions = np.concatenate([ep["actions"], np.zeros_like(ep["actions"][:1])])
        for t, (s, a) in enumerate(zip(ep["states"], actions)):
            for key, value in (("observation.state", s.tolist()), ("action", a.tolist()),
                               ("timestamp", t / fps), ("frame_index", t), ("episode_index", e),
                               ("index", len(rows["index"])), ("task_index", ep["task"]),
                               ("mode", ep["mode"])):
                rows[key].append(value)
    table = pa.table(rows)
    cut = [0, *(table.num_rows * (i + 1) // files for i in range(files))]
    for i in range(files):
        part = table.slice(cut[i], cut[i + 1] - cut[i])
        atomic_write(root / "data" / "chunk-000" / f"file-{i:03d}.parquet",
                     lambda tmp, part=part: pq.write_table(part, tmp))
    return root
