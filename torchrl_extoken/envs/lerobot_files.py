"""Demos from LeRobot dataset folders (codebase v2.x and v3.0), read without ``lerobot``.

:func:`demos_from_lerobot` reads ``meta/info.json``, the frames in ``data/**/*.parquet``
(``episode_index``, ``frame_index``, ``task_index``, ``observation.state``, ``action``)
and the task strings in ``meta/tasks.parquet`` (v3.0) or ``meta/tasks.jsonl`` (v2.x) with
pyarrow (extra ``[lerobot]``), by the alignment rule of :mod:`.demo_files`. Parquet
columns are read as arrays and metadata as JSON: nothing is unpickled.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..utils import read_json_file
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

__all__ = ["demos_from_lerobot"]


def _lerobot_tasks(pq, root: Path) -> dict[int, str]:
    """``task_index -> task string`` of a LeRobot dataset (v3.0 parquet, v2.x jsonl)."""
    table_file, legacy = root / "meta" / "tasks.parquet", root / "meta" / "tasks.jsonl"
    if table_file.is_file():
        table = _parquet(pq.read_table, table_file)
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
        return _jsonl_tasks(legacy)
    return {}


def _jsonl_tasks(file: Path) -> dict[int, str]:
    """``task_index -> task string`` of a v2.x ``meta/tasks.jsonl``, each bad line named."""
    try:
        lines = file.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise DemoFileError(file, "meta/tasks.jsonl", "is not UTF-8 text (random bytes?).") \
            from None
    tasks = {}
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            tasks[int(row["task_index"])] = str(row["task"])
        except (ValueError, TypeError, KeyError) as err:
            raise DemoFileError(file, f"line {number}", f"is not a JSON object with an integer "
                                f"'task_index' and a 'task' ({type(err).__name__}: {err}); got "
                                f"{line[:80]!r}.") from None
    return tasks


def _parquet(read, file: Path, **kwargs):
    """``read(file, **kwargs)`` of pyarrow; a file that is not parquet is named."""
    try:
        return read(file, **kwargs)
    except (OSError, ValueError) as err:  # pyarrow's ArrowInvalid is a ValueError
        raise DemoFileError(file, "(parquet)", f"is not a readable parquet file (empty, "
                            f"truncated or random bytes?): {err}") from None


def _lerobot_frames(pq, root: Path, columns: list[str]) -> tuple[dict, list[Path], np.ndarray]:
    """Every frame's ``columns`` (one flat list each), the parquet files, and each frame's
    file index."""
    files = sorted((root / "data").glob("**/*.parquet"))
    if not files:
        raise DemoFileError(root / "data", "*.parquet", "no parquet file: an empty dataset.")
    flat = {c: [] for c in columns}
    owner = []
    for i, file in enumerate(files):
        names = _parquet(pq.read_schema, file).names
        for column in columns:
            if column not in names:
                raise DemoFileError(file, column, f"is missing (columns {names}).")
        table = _parquet(pq.read_table, file, columns=columns)
        for column in columns:
            flat[column] += table[column].to_pylist()
        owner += [i] * table.num_rows
    if not owner:
        raise DemoFileError(files[0], "data", "holds no frame: an empty dataset.")
    return flat, files, np.asarray(owner)


def _lerobot_ints(files: list[Path], owner: np.ndarray, key: str, values: list, *,
                  low: int = 0) -> np.ndarray:
    """A per-frame integer column; a null or non-integer entry is named with its file."""
    bad = next((r for r, v in enumerate(values) if isinstance(v, bool)
                or not isinstance(v, int | np.integer) or v < low), None)
    if bad is not None:
        raise DemoFileError(files[owner[bad]], key, f"holds {values[bad]!r} at frame row "
                            f"{bad}, expected integers >= {low}.")
    return np.asarray(values, dtype=np.int64)


def _lerobot_vectors(file, key: str, values: list, rows: np.ndarray) -> np.ndarray:
    try:
        array = np.asarray([values[r] for r in rows], dtype=np.float64)
    except (TypeError, ValueError):
        raise DemoFileError(file, key, "holds vectors of different lengths (or no "
                            "numbers).") from None
    return numeric_rows(file, key, array)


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
            vectors of different lengths or of another width than the first episode's,
            an episode whose frames skip, an index column with a null or a negative
            entry, or a file that is not readable parquet or JSON.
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
    pq = require_extra("pyarrow.parquet", "lerobot", "demos_from_lerobot")
    root = Path(root)
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        raise DemoFileError(info_file, "meta/info.json", "is missing: not a LeRobot dataset.")
    try:
        info = read_json_file(info_file, "LeRobot info file")
    except ValueError:
        raise DemoFileError(info_file, "meta/info.json", "is not a JSON object (empty, "
                            "truncated or random bytes?).") from None
    keys = state_key_list(state_keys)
    extra = [c for c in (success_key, mode_key) if c is not None]
    columns = list(dict.fromkeys(["episode_index", "frame_index", task_key, action_key,
                                  *(k for k, _ in keys), *extra]))
    flat, files, owner = _lerobot_frames(pq, root, columns)
    episode, frame, task = (_lerobot_ints(files, owner, key, flat[key])
                            for key in ("episode_index", "frame_index", task_key))
    mode = None if mode_key is None else _lerobot_ints(files, owner, mode_key, flat[mode_key],
                                                       low=-1)
    file_tasks = _lerobot_tasks(pq, root)
    trajs, widths = [], {}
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
        s, a = episode_rows(file, where, states, actions, next_state=None, action_key=action_key)
        check_width(widths, file, f"{where}{'+'.join(k for k, _ in keys)}", "state",
                     s.shape[1])
        check_width(widths, file, f"{where}{action_key}", "action", a.shape[1])
        if task_ids is not None and int(ep) not in task_ids:
            raise ValueError(f"task_ids names no task for episode {int(ep)}.")
        trajs.append({
            "observation": s, "action": a,
            "task_id": int(task[rows[0]]) if task_ids is None else int(task_ids[int(ep)]),
            "success": True if success_key is None else any(flat[success_key][r] for r in rows),
            "mode": -1 if mode is None else int(mode[rows[0]])})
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
