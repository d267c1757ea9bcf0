"""Demos from the files users already have: robomimic / LIBERO HDF5 (LeRobot: :mod:`.lerobot_files`).

Both readers turn a file's episodes into trajectories for
:func:`~.user_demos.demos_from_trajectories`, so the result is a
:class:`~.dataset.DemoDataset` that :func:`~torchrl_extoken.tokens.fit_tokens`, the warm-up
and :func:`~torchrl_extoken.recipes.prepare_rl` take as they take the embedded experts'.
The user names the observation keys that make the state vector (concatenated in the
given order, optionally a column range of each) and the :class:`~.user_demos.StateLayout`
that says where the end effector, the gripper and the objects sit in that vector.

* :func:`demos_from_hdf5`: robomimic's layout, which LIBERO ships one file per task:
  ``data/demo_<i>/`` with ``actions``, ``obs/<key>``, optionally ``next_obs/<key>``,
  ``rewards``, ``dones``, and the env and problem info as JSON attributes of ``data``
  (extra ``[hdf5]``, h5py);
* :func:`demos_from_lerobot`: LeRobot's dataset folder (codebase v2.x or v3.0):
  ``meta/info.json``, frames in ``data/**/*.parquet`` with ``episode_index``,
  ``frame_index``, ``task_index``, ``observation.state`` and ``action``, and the task
  strings in ``meta/tasks.parquet`` (v3.0) or ``meta/tasks.jsonl`` (v2.x) (extra
  ``[lerobot]``, pyarrow; the ``lerobot`` package is not needed).

**Alignment.** State ``t`` and action ``t`` are the file's row ``t`` (the convention of
robomimic, LIBERO and LeRobot). A file with no observation after the last action
(LIBERO, LeRobot) gives ``T`` states and ``T - 1`` actions: the last action leads to a
state the file does not hold, so it is dropped. With ``next_obs`` (robomimic) the last
``next_obs`` row is the state after the last action, and every action is kept.

Nothing is unpickled: HDF5 datasets and parquet columns are read as arrays, attributes
and metadata as JSON.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .dataset import DemoDataset
from .demo_file_checks import (
    DemoFileError,
    StateKey,
    check_width,
    episode_rows,
    numeric_rows,
    require_extra,
    state_key_list,
)
from .user_demos import StateLayout, demos_from_trajectories

__all__ = ["demos_from_hdf5"]


_DEMO_NAME = re.compile(r"demo_(\d+)$")


def _read(file, key: str, group, name: str) -> np.ndarray:
    """``group[name]`` read whole; a damaged dataset is named (h5py raises ``OSError``)."""
    try:
        return group[name][()]
    except (OSError, KeyError, RuntimeError, TypeError) as err:
        raise DemoFileError(file, key, f"cannot be read (a truncated or damaged file?): "
                            f"{type(err).__name__}: {err}") from None


def _group(h5py, file, key: str, parent, name: str):
    """``parent[name]``, which must be an HDF5 group (robomimic's layout)."""
    node = parent[name]
    if not isinstance(node, h5py.Group):
        raise DemoFileError(file, key, f"is a {type(node).__name__}, expected a group of "
                            "datasets (robomimic's layout).")
    return node


def _concat(file, where: str, group, keys: list[tuple[str, slice]]) -> np.ndarray:
    parts = []
    for key, columns in keys:
        if key not in group:
            raise DemoFileError(file, f"{where}{key}", "is missing (state_keys names it).")
        part = numeric_rows(file, f"{where}{key}", _read(file, f"{where}{key}", group, key))[:, columns]
        if parts and part.shape[0] != parts[0].shape[0]:
            raise DemoFileError(file, f"{where}{key}",
                                f"has {part.shape[0]} steps, {where}{keys[0][0]} "
                                f"{parts[0].shape[0]}: an episode's entries must have one row "
                                "per step.")
        parts.append(part)
    return np.concatenate(parts, axis=1)


def _attr_json(group, name: str) -> dict:
    value = group.attrs.get(name)
    if value is None:
        return {}
    if isinstance(value, bytes):
        value = value.decode()
    try:
        parsed = json.loads(str(value))
    except json.JSONDecodeError:
        return {}
    return parsed if isinstance(parsed, dict) else {}


def _replayed(file, where: str, demo, replay, task_id: int) -> np.ndarray:
    """The env's states at a demo's recorded sim ``states``, by the user's ``replay``."""
    if "states" not in demo:
        raise DemoFileError(file, f"{where}states", "is missing (replay= reads the sim states).")
    raw = np.asarray(demo["states"][()])
    if raw.dtype.kind not in "fiu" or raw.ndim != 2 or len(raw) == 0:
        raise DemoFileError(file, f"{where}states",
                            f"must be numeric [T, D] with T >= 1, got {raw.dtype} "
                            f"{list(raw.shape)}.")
    if not np.isfinite(raw).all():
        row = int(np.flatnonzero(~np.isfinite(raw).all(axis=1))[0])
        raise DemoFileError(file, f"{where}states",
                            f"holds a non-finite value (NaN or inf) at step {row}.")
    states = np.asarray(replay(task_id, raw.astype(np.float64)), dtype=np.float32)
    if states.ndim != 2 or len(states) != len(raw):
        raise ValueError(f"replay({task_id}, states of {file}:{where}states) returned shape "
                         f"{list(states.shape)}, expected [{len(raw)}, S].")
    return states


def _hdf5_file(h5py, file: Path, keys, action_key: str, image_key: str | None,
               task_id: int, widths: dict, replay=None) -> tuple[list[dict], dict]:
    """The trajectories of one robomimic/LIBERO file, and its env and problem info."""
    try:
        handle = h5py.File(file, "r")
    except OSError as err:  # an empty, truncated or random-byte file
        raise DemoFileError(file, "/", f"is not a readable HDF5 file (empty, truncated or "
                            f"not HDF5?): {err}") from None
    try:
        with handle as f:
            return _hdf5_demos(h5py, file, f, keys, action_key, image_key, task_id, widths,
                               replay)
    except OSError as err:  # damaged past the superblock
        raise DemoFileError(file, "/", f"cannot be read (a truncated or damaged file?): "
                            f"{err}") from None


def _hdf5_demos(h5py, file: Path, f, keys, action_key: str, image_key: str | None,
                task_id: int, widths: dict, replay=None) -> tuple[list[dict], dict]:
    """:func:`_hdf5_file`'s reading of the open file ``f``."""
    if "data" not in f:
        raise DemoFileError(file, "data", "is missing: not a robomimic/LIBERO demo file.")
    data = _group(h5py, file, "data", f, "data")
    names = sorted((n for n in data if _DEMO_NAME.match(n)),
                   key=lambda n: int(_DEMO_NAME.match(n).group(1)))
    if not names:
        raise DemoFileError(file, "data", "holds no demo_<i> group (an empty file).")
    trajs = []
    for name in names:
        where = f"data/{name}/"
        demo = _group(h5py, file, where.rstrip("/"), data, name)
        if "obs" not in demo and (replay is None or image_key is not None):
            raise DemoFileError(file, f"{where}obs", "is missing.")
        if action_key not in demo:
            raise DemoFileError(file, f"{where}{action_key}", "is missing (the action key).")
        if replay is None:
            states = _concat(file, f"{where}obs/",
                             _group(h5py, file, f"{where}obs", demo, "obs"), keys)
        else:
            states = _replayed(file, where, demo, replay, task_id)
        actions = numeric_rows(file, f"{where}{action_key}",
                           _read(file, f"{where}{action_key}", demo, action_key))
        next_state = None
        if "next_obs" in demo and replay is None:
            next_obs = _group(h5py, file, f"{where}next_obs", demo, "next_obs")
            if all(k in next_obs for k, _ in keys):
                next_state = _concat(file, f"{where}next_obs/", next_obs, keys)
        s, a = episode_rows(file, where, states, actions, next_state=next_state,
                        action_key=action_key)
        check_width(widths, file, f"{where}obs", "state", s.shape[1])
        check_width(widths, file, f"{where}{action_key}", "action", a.shape[1])
        traj = {"observation": s, "action": a, "task_id": task_id,
                "success": _hdf5_success(file, where, demo),
                "mode": _hdf5_mode(file, where, demo)}
        if image_key is not None:
            traj["image"] = _hdf5_image(file, f"{where}obs/{image_key}", demo["obs"],
                                        image_key, states.shape[0], s.shape[0])
        trajs.append(traj)
    problem = _attr_json(data, "problem_info")
    env_args = _attr_json(data, "env_args")
    info = {"file": str(file), "demos": len(names),
            "env_name": str(env_args.get("env_name", data.attrs.get("env_name", ""))),
            "problem_name": str(problem.get("problem_name", "")),
            "instruction": str(problem.get("language_instruction", ""))}
    return trajs, info


def _hdf5_success(file, where: str, demo) -> bool:
    # LIBERO and robomimic keep successful demos only and mark the last step's reward
    if "rewards" not in demo:
        return True
    rewards = np.asarray(_read(file, f"{where}rewards", demo, "rewards"))
    if rewards.size == 0:
        return True
    return bool(numeric_rows(file, f"{where}rewards", rewards.reshape(-1)).max() > 0)


def _hdf5_mode(file, where: str, demo) -> int:
    mode = demo.attrs.get("mode", -1)
    if isinstance(mode, np.ndarray) and mode.size == 1:
        mode = mode.item()
    if isinstance(mode, bool | np.bool_) or not isinstance(mode, int | np.integer):
        raise DemoFileError(file, f"{where}@mode", f"is {mode!r}, expected an integer "
                            "behaviour mode (or no attribute).")
    return int(mode)


def _hdf5_image(file, key: str, obs, image_key: str, n_rows: int, n_states: int):
    if image_key not in obs:
        raise DemoFileError(file, key, "is missing (image_key names it).")
    frames = np.asarray(_read(file, key, obs, image_key))
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != n_rows:
        raise DemoFileError(file, key, f"must be uint8 [T, H, W, C] with T = {n_rows}, got "
                            f"{frames.dtype} {list(frames.shape)}.")
    frames = np.moveaxis(frames, -1, 1)  # robomimic stores HWC; the demo layout is CHW
    if n_states > n_rows:  # the state after the last action has no frame: hold the last one
        frames = np.concatenate([frames, frames[-1:]])
    return frames[:n_states]


def demos_from_hdf5(
    files: str | os.PathLike | Sequence[str | os.PathLike],
    layout: StateLayout,
    *,
    state_keys: Sequence[StateKey] | None = None,
    action_key: str = "actions",
    task_ids: Sequence[int] | None = None,
    task_names: Sequence[str] | None = None,
    instructions: Sequence[str] | None = None,
    image_key: str | None = None,
    replay: Callable[[int, np.ndarray], np.ndarray] | None = None,
    name: str = "hdf5",
    max_steps: int | None = None,
    path: str | os.PathLike | None = None,
) -> DemoDataset:
    """A :class:`~.dataset.DemoDataset` of robomimic / LIBERO HDF5 demo files.

    Each file holds ``data/demo_<i>/`` groups (read in the order of ``i``) with the action
    key, ``obs/<key>`` for every state key, optionally ``next_obs/<key>`` and ``rewards``
    (a demo succeeded when a reward is positive; without ``rewards`` it did). A demo
    group's integer attribute ``mode``, where a file carries it, is the demo's behaviour
    mode. LIBERO's proprioception is ``ee_pos`` (3), ``ee_ori`` (3), ``gripper_states``
    (2 finger joints), ``joint_states`` (7); its cameras ``agentview_rgb`` and
    ``eye_in_hand_rgb``. Its sim ``states`` hold the objects, but only as MuJoCo's flat
    state: replay them in the scene to get object positions, or use a
    proprioception-only layout (``objects=()``), as below.

    Args:
        files: one file or a list; by default file ``i`` is task ``i`` (LIBERO ships one
            file per task).
        layout (StateLayout): where the end effector, gripper, objects (and goal) sit in
            the state vector that ``state_keys`` make.

    Keyword Args:
        state_keys (sequence): the ``obs`` keys concatenated into the state, each a key or
            ``(key, slice)`` for a column range (e.g. ``("gripper_states", slice(0, 1))``).
            Required unless ``replay`` is given.
        action_key (str): the demo group's action dataset. Defaults to ``"actions"``.
        task_ids (sequence of int, optional): one task id per file (files may share one).
        task_names (sequence of str, optional): one name per task id (default: the file
            names without ``.hdf5`` and LIBERO's ``_demo`` suffix).
        instructions (sequence of str, optional): one per task id (default: the files'
            ``problem_info["language_instruction"]``, else the names as words).
        image_key (str, optional): an ``obs`` key of uint8 ``[T, H, W, C]`` frames, stored
            as ``("observation", "image")`` ``[C, H, W]``. The tokens need only the states.
        replay (callable, optional): ``replay(task_id, sim_states [T, D]) -> [T, S]``: the
            states come from the demo group's ``states`` dataset (MuJoCo's flat sim states,
            as LIBERO records them) replayed in the env, instead of ``obs`` keys, e.g.
            :meth:`~torchrl_extoken.envs.RealLiberoEnv.replay_states`, so that the demos
            hold the env's own state vector, objects included.
        name (str): the dataset's env name. Defaults to ``"hdf5"``.
        max_steps (int, optional): the padded length (default: the longest demo).
        path (path, optional): written there atomically, and returned memory-mapped.

    Returns:
        a :class:`~.dataset.DemoDataset`; ``meta["source"]`` records each file's env and
        problem info.

    Raises:
        DemoFileError: naming the file and the key that is missing, not numeric, not
            finite, empty, of another length than the episode's other entries or of
            another width than the first demo's, or a file that is not readable HDF5
            (empty, truncated, random bytes: key ``"/"``).
        ImportError: without h5py (extra ``[hdf5]``).

    Example:
        >>> import h5py, tempfile, os
        >>> file = os.path.join(tempfile.mkdtemp(), "put_the_bowl_on_the_plate_demo.hdf5")
        >>> with h5py.File(file, "w") as f:
        ...     demo = f.create_group("data/demo_0")
        ...     demo["actions"] = np.zeros((5, 7))
        ...     demo["obs/ee_pos"] = np.zeros((5, 3))
        ...     demo["obs/gripper_states"] = np.zeros((5, 2))
        >>> layout = StateLayout(ee=slice(0, 3), gripper=slice(3, 4))
        >>> ds = demos_from_hdf5(file, layout,
        ...                      state_keys=["ee_pos", ("gripper_states", slice(0, 1))])
        >>> ds.meta["task_names"], int(ds.td["length"][0])
        (['put_the_bowl_on_the_plate'], 4)
    """
    h5py = require_extra("h5py", "hdf5", "demos_from_hdf5")
    files = [Path(files)] if isinstance(files, str | os.PathLike) else [Path(f) for f in files]
    if not files:
        raise ValueError("files is empty: give at least one HDF5 demo file.")
    ids = list(range(len(files))) if task_ids is None else [int(t) for t in task_ids]
    if len(ids) != len(files) or min(ids) < 0:
        raise ValueError(f"task_ids must give one task id >= 0 per file ({len(files)} files), "
                         f"got {task_ids!r}.")
    if replay is not None and not callable(replay):
        raise TypeError(f"replay must be callable (task_id, sim_states) -> states, got "
                        f"{type(replay).__name__}.")
    if state_keys is None and replay is None:
        raise ValueError("state_keys is missing: name the observation keys of the state, "
                         "or give replay= to replay the files' sim states.")
    keys = [] if state_keys is None else state_key_list(state_keys)
    trajs, infos, widths = [], [], {}
    for file, task in zip(files, ids):
        if not file.is_file():
            raise FileNotFoundError(f"{file}: no such HDF5 demo file.")
        file_trajs, info = _hdf5_file(h5py, file, keys, action_key, image_key, task, widths,
                                      replay)
        trajs += file_trajs
        infos.append({**info, "task_id": task})
    first = {info["task_id"]: info for info in reversed(infos)}
    n_tasks = max(ids) + 1
    if task_names is None:
        if len(first) != n_tasks:
            raise ValueError(f"task ids {sorted(first)} leave gaps: give task_names for all "
                             f"{n_tasks} tasks.")
        task_names = [re.sub(r"_demo$", "", Path(first[t]["file"]).stem) for t in range(n_tasks)]
    if instructions is None:
        instructions = [first[t]["instruction"] if t in first and first[t]["instruction"]
                        else str(task_names[t]).replace("_", " ") for t in range(len(task_names))]
    return demos_from_trajectories(
        trajs, layout, task_names=task_names, instructions=instructions, name=name,
        max_steps=max_steps, path=path,
        meta={"source": {"format": "hdf5", "state_keys": [k for k, _ in keys],
                         "replayed": replay is not None,
                         "action_key": action_key, "files": infos}})
