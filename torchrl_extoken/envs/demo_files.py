"""Demos from the files users already have: robomimic / LIBERO HDF5 and LeRobot datasets.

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

import importlib
import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .dataset import DemoDataset
from .user_demos import StateLayout, demos_from_trajectories

__all__ = ["DemoFileError", "StateKey", "demos_from_hdf5", "demos_from_lerobot"]

#: an observation key, or ``(key, columns)`` to take a column range of it
StateKey = str | tuple[str, slice]

_DEMO_NAME = re.compile(r"demo_(\d+)$")


class DemoFileError(ValueError):
    """A demo file that cannot be read as demos; the message names the file and the key.

    Example:
        >>> str(DemoFileError("a.hdf5", "data/demo_0/actions", "is missing"))
        'a.hdf5: data/demo_0/actions: is missing'
    """

    def __init__(self, file, key: str, problem: str):
        super().__init__(f"{file}: {key}: {problem}")
        self.file, self.key = str(file), key


def _require(module: str, extra: str, reader: str):
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{reader} needs {module}, which is not installed: "
                          f"pip install 'torchrl-extoken[{extra}]' (or -e \".[{extra}]\").") from err


def _state_keys(state_keys: Sequence[StateKey]) -> list[tuple[str, slice]]:
    if isinstance(state_keys, str):
        state_keys = [state_keys]
    out = []
    for entry in state_keys:
        key, columns = (entry, slice(None)) if isinstance(entry, str) else entry
        if not isinstance(key, str) or not isinstance(columns, slice):
            raise TypeError(f"state_keys entries must be a key or (key, slice), got {entry!r}.")
        out.append((key, columns))
    if not out:
        raise ValueError("state_keys is empty: name the observation keys of the state.")
    return out


def _numeric(file, key: str, value) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "fiub":
        raise DemoFileError(file, key, f"holds {array.dtype}, expected numbers.")
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] == 0:
        raise DemoFileError(file, key, f"must be [T, d] with T >= 1, got {list(array.shape)}.")
    if not np.isfinite(array).all():
        row = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise DemoFileError(file, key, f"holds a non-finite value (NaN or inf) at step {row}.")
    return array.astype(np.float32)


def _episode(file, where: str, states: np.ndarray, actions: np.ndarray, *,
             next_state: np.ndarray | None, action_key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(states [T + 1, S], actions [T, A])`` of one episode's rows, by the alignment rule."""
    if states.shape[0] != actions.shape[0]:
        raise DemoFileError(file, f"{where}{action_key}",
                            f"has {actions.shape[0]} steps, the observations {states.shape[0]}: "
                            "an episode's entries must have one row per step.")
    if next_state is not None:
        return np.concatenate([states, next_state[-1:]]), actions
    if states.shape[0] < 2:
        raise DemoFileError(file, where.rstrip("/") or action_key,
                            "has 1 step: with no next observation it needs at least 2.")
    return states, actions[:-1]


def _concat(file, where: str, group, keys: list[tuple[str, slice]]) -> np.ndarray:
    parts = []
    for key, columns in keys:
        if key not in group:
            raise DemoFileError(file, f"{where}{key}", "is missing (state_keys names it).")
        part = _numeric(file, f"{where}{key}", group[key][()])[:, columns]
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


def _hdf5_file(h5py, file: Path, keys, action_key: str, image_key: str | None,
               task_id: int) -> tuple[list[dict], dict]:
    """The trajectories of one robomimic/LIBERO file, and its env and problem info."""
    with h5py.File(file, "r") as f:
        if "data" not in f:
            raise DemoFileError(file, "data", "is missing: not a robomimic/LIBERO demo file.")
        data = f["data"]
        names = sorted((n for n in data if _DEMO_NAME.match(n)),
                       key=lambda n: int(_DEMO_NAME.match(n).group(1)))
        if not names:
            raise DemoFileError(file, "data", "holds no demo_<i> group (an empty file).")
        trajs = []
        for name in names:
            demo, where = data[name], f"data/{name}/"
            if "obs" not in demo:
                raise DemoFileError(file, f"{where}obs", "is missing.")
            if action_key not in demo:
                raise DemoFileError(file, f"{where}{action_key}", "is missing (the action key).")
            states = _concat(file, f"{where}obs/", demo["obs"], keys)
            actions = _numeric(file, f"{where}{action_key}", demo[action_key][()])
            next_state = None
            if "next_obs" in demo and all(k in demo["next_obs"] for k, _ in keys):
                next_state = _concat(file, f"{where}next_obs/", demo["next_obs"], keys)
            s, a = _episode(file, where, states, actions, next_state=next_state,
                            action_key=action_key)
            traj = {"observation": s, "action": a, "task_id": task_id,
                    "success": _hdf5_success(demo), "mode": int(demo.attrs.get("mode", -1))}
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


def _hdf5_success(demo) -> bool:
    # LIBERO and robomimic keep successful demos only and mark the last step's reward
    if "rewards" not in demo:
        return True
    rewards = np.asarray(demo["rewards"][()])
    return bool(rewards.size == 0 or rewards.max() > 0)


def _hdf5_image(file, key: str, obs, image_key: str, n_rows: int, n_states: int):
    if image_key not in obs:
        raise DemoFileError(file, key, "is missing (image_key names it).")
    frames = np.asarray(obs[image_key][()])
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
    state_keys: Sequence[StateKey],
    action_key: str = "actions",
    task_ids: Sequence[int] | None = None,
    task_names: Sequence[str] | None = None,
    instructions: Sequence[str] | None = None,
    image_key: str | None = None,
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
        action_key (str): the demo group's action dataset. Defaults to ``"actions"``.
        task_ids (sequence of int, optional): one task id per file (files may share one).
        task_names (sequence of str, optional): one name per task id (default: the file
            names without ``.hdf5`` and LIBERO's ``_demo`` suffix).
        instructions (sequence of str, optional): one per task id (default: the files'
            ``problem_info["language_instruction"]``, else the names as words).
        image_key (str, optional): an ``obs`` key of uint8 ``[T, H, W, C]`` frames, stored
            as ``("observation", "image")`` ``[C, H, W]``. The tokens need only the states.
        name (str): the dataset's env name. Defaults to ``"hdf5"``.
        max_steps (int, optional): the padded length (default: the longest demo).
        path (path, optional): written there atomically, and returned memory-mapped.

    Returns:
        a :class:`~.dataset.DemoDataset`; ``meta["source"]`` records each file's env and
        problem info.

    Raises:
        DemoFileError: naming the file and the key that is missing, not numeric, not
            finite, empty, or of another length than the episode's other entries.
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
    h5py = _require("h5py", "hdf5", "demos_from_hdf5")
    files = [Path(files)] if isinstance(files, str | os.PathLike) else [Path(f) for f in files]
    if not files:
        raise ValueError("files is empty: give at least one HDF5 demo file.")
    ids = list(range(len(files))) if task_ids is None else [int(t) for t in task_ids]
    if len(ids) != len(files) or min(ids) < 0:
        raise ValueError(f"task_ids must give one task id >= 0 per file ({len(files)} files), "
                         f"got {task_ids!r}.")
    keys = _state_keys(state_keys)
    trajs, infos = [], []
    for file, task in zip(files, ids):
        if not file.is_file():
            raise FileNotFoundError(f"{file}: no such HDF5 demo file.")
        file_trajs, info = _hdf5_file(h5py, file, keys, action_key, image_key, task)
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
                         "action_key": action_key, "files": infos}})


def _lerobot_tasks(pq, root: Path) -> dict[int, str]:
    """``task_index -> task string`` of a LeRobot dataset (v3.0 parquet, v2.x jsonl)."""
    table_file, legacy = root / "meta" / "tasks.parquet", root / "meta" / "tasks.jsonl"
    if table_file.is_file():
        table = pq.read_table(table_file)
        # LeRobot writes a pandas frame indexed by the task string: its index is a column
        index = (table.schema.pandas_metadata or {}).get("index_columns", [])
        candidates = ["task", *(c for c in index if isinstance(c, str)), "__index_level_0__"]
        text = next((c for c in candidates if c in table.column_names), None)
        if text is None or "task_index" not in table.column_names:
            raise DemoFileError(table_file, "task_index", f"or the task column is missing "
                                f"(columns {table.column_names}).")
        return dict(zip((int(i) for i in table["task_index"].to_pylist()),
                        (str(t) for t in table[text].to_pylist())))
    if legacy.is_file():
        rows = [json.loads(line) for line in legacy.read_text().splitlines() if line.strip()]
        return {int(r["task_index"]): str(r["task"]) for r in rows}
    return {}


def _lerobot_frames(pq, root: Path, columns: list[str]) -> tuple[dict, list[Path], np.ndarray]:
    """Every frame's ``columns`` (one flat list each), the parquet files, and each frame's
    file index."""
    files = sorted((root / "data").glob("**/*.parquet"))
    if not files:
        raise DemoFileError(root / "data", "*.parquet", "no parquet file: an empty dataset.")
    flat = {c: [] for c in columns}
    owner = []
    for i, file in enumerate(files):
        names = pq.read_schema(file).names
        for column in columns:
            if column not in names:
                raise DemoFileError(file, column, f"is missing (columns {names}).")
        table = pq.read_table(file, columns=columns)
        for column in columns:
            flat[column] += table[column].to_pylist()
        owner += [i] * table.num_rows
    if not owner:
        raise DemoFileError(files[0], "data", "holds no frame: an empty dataset.")
    return flat, files, np.asarray(owner)


def _lerobot_vectors(file, key: str, values: list, rows: np.ndarray) -> np.ndarray:
    try:
        array = np.asarray([values[r] for r in rows], dtype=np.float64)
    except (TypeError, ValueError):
        raise DemoFileError(file, key, "holds vectors of different lengths (or no "
                            "numbers).") from None
    return _numeric(file, key, array)


def demos_from_lerobot(
    root: str | os.PathLike,
    layout: StateLayout,
    *,
    state_keys: Sequence[StateKey] = ("observation.state",),
    action_key: str = "action",
    task_key: str = "task_index",
    task_ids: Mapping[int, int] | None = None,
    task_names: Sequence[str] | None = None,
    success_key: str | None = None,
    mode_key: str | None = None,
    name: str | None = None,
    max_steps: int | None = None,
    path: str | os.PathLike | None = None,
) -> DemoDataset:
    """A :class:`~.dataset.DemoDataset` of a LeRobot dataset folder, read with pyarrow.

    The frames (one parquet row each, under ``data/``) group by ``episode_index`` and
    order by ``frame_index``, which must run ``0 .. F - 1``. An episode's task is its
    first frame's ``task_key``; the task strings come from ``meta/tasks.parquet`` or
    ``meta/tasks.jsonl``, and serve as task names and instructions. Video and image
    features are not read: the state path is enough for the tokens.

    Args:
        root: the dataset folder (with ``meta/info.json``).
        layout (StateLayout): where the end effector, gripper, objects (and goal) sit in
            the state vector that ``state_keys`` make.

    Keyword Args:
        state_keys (sequence): the vector features concatenated into the state, each a
            key or ``(key, slice)``. Defaults to ``("observation.state",)``.
        action_key (str): the action feature. Defaults to ``"action"``.
        task_key (str): the per-frame task column. Defaults to ``"task_index"``.
        task_ids (mapping, optional): ``episode_index -> task id``, instead of the file's
            tasks (then give ``task_names``).
        task_names (sequence of str, optional): one name per task id (default: the
            dataset's task strings, by ``task_index``).
        success_key (str, optional): a per-frame bool column (e.g. ``"next.success"``);
            an episode succeeded when any frame did. Default: every episode did.
        mode_key (str, optional): a per-frame int column holding the behaviour mode.
        name (str, optional): the dataset's env name (default: the folder's name).
        max_steps (int, optional): the padded length (default: the longest episode).
        path (path, optional): written there atomically, and returned memory-mapped.

    Returns:
        a :class:`~.dataset.DemoDataset` (an episode of F frames gives F - 1 actions).

    Raises:
        DemoFileError: naming the file and the key that is missing, not finite, of
            vectors of different lengths, or an episode whose frames skip.
        ImportError: without pyarrow (extra ``[lerobot]``).

    Example:
        >>> import json, os, tempfile
        >>> import pyarrow as pa, pyarrow.parquet as pq
        >>> root = tempfile.mkdtemp()
        >>> os.makedirs(f"{root}/meta"); os.makedirs(f"{root}/data/chunk-000")
        >>> with open(f"{root}/meta/info.json", "w") as f:
        ...     json.dump({"codebase_version": "v3.0", "fps": 10}, f)
        >>> pq.write_table(pa.table({"task_index": [0], "task": ["push it"]}),
        ...                f"{root}/meta/tasks.parquet")
        >>> pq.write_table(pa.table({"episode_index": [0] * 4, "frame_index": [0, 1, 2, 3],
        ...                          "task_index": [0] * 4, "observation.state": [[0.0] * 4] * 4,
        ...                          "action": [[0.0] * 3] * 4}),
        ...                f"{root}/data/chunk-000/file-000.parquet")
        >>> ds = demos_from_lerobot(root, StateLayout(ee=slice(0, 3), gripper=slice(3, 4)))
        >>> ds.meta["instructions"], int(ds.td["length"][0])
        (['push it'], 3)
    """
    pq = _require("pyarrow.parquet", "lerobot", "demos_from_lerobot")
    root = Path(root)
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        raise DemoFileError(info_file, "meta/info.json", "is missing: not a LeRobot dataset.")
    info = json.loads(info_file.read_text())
    keys = _state_keys(state_keys)
    extra = [c for c in (success_key, mode_key) if c is not None]
    columns = list(dict.fromkeys(["episode_index", "frame_index", task_key, action_key,
                                  *(k for k, _ in keys), *extra]))
    flat, files, owner = _lerobot_frames(pq, root, columns)
    episode = np.asarray(flat["episode_index"], dtype=np.int64)
    frame = np.asarray(flat["frame_index"], dtype=np.int64)
    task = np.asarray(flat[task_key], dtype=np.int64)
    file_tasks = _lerobot_tasks(pq, root)
    trajs = []
    for ep in np.unique(episode):
        rows = np.flatnonzero(episode == ep)
        rows = rows[np.argsort(frame[rows], kind="stable")]
        file, where = files[owner[rows[0]]], f"episode {int(ep)}: "
        if not np.array_equal(frame[rows], np.arange(len(rows))):
            raise DemoFileError(file, f"{where}frame_index",
                                f"runs {frame[rows][:8].tolist()}..., expected 0 .. "
                                f"{len(rows) - 1} (a missing or repeated frame).")
        states = np.concatenate([_lerobot_vectors(file, f"{where}{k}", flat[k], rows)[:, cols]
                                 for k, cols in keys], axis=1)
        actions = _lerobot_vectors(file, f"{where}{action_key}", flat[action_key], rows)
        s, a = _episode(file, where, states, actions, next_state=None, action_key=action_key)
        if task_ids is not None and int(ep) not in task_ids:
            raise ValueError(f"task_ids names no task for episode {int(ep)}.")
        trajs.append({
            "observation": s, "action": a,
            "task_id": int(task[rows[0]]) if task_ids is None else int(task_ids[int(ep)]),
            "success": True if success_key is None else any(flat[success_key][r] for r in rows),
            "mode": -1 if mode_key is None else int(flat[mode_key][rows[0]])})
    if task_names is None:
        if task_ids is not None:
            raise ValueError("task_ids was given: give task_names, one per task id.")
        n_tasks = max(max(file_tasks, default=-1), int(task.max())) + 1
        missing = [t for t in range(n_tasks) if t not in file_tasks]
        if missing:
            raise DemoFileError(root / "meta", "tasks", f"names no task for task_index {missing}.")
        task_names = [file_tasks[t] for t in range(n_tasks)]
    return demos_from_trajectories(
        trajs, layout, task_names=task_names, instructions=list(task_names),
        name=name or root.name, max_steps=max_steps, path=path,
        meta={"source": {"format": "lerobot", "root": str(root),
                         "codebase_version": str(info.get("codebase_version", "")),
                         "fps": info.get("fps"), "state_keys": [k for k, _ in keys],
                         "action_key": action_key}})
