"""The users' demo files (``demos_from_hdf5``, ``demos_from_lerobot``), damaged every way.

Each case writes a small file in the real layout (h5py, pyarrow), damages it (a key
missing, episodes of mismatched lengths, an empty file, NaN actions, random bytes, a
truncated file, another layout, entries of the wrong type), reads it, and must get a
:class:`~torchrl_extoken.envs.DemoFileError` whose message names the file and the key.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fault_battery import NAN, Fault, expect_fault

h5py = pytest.importorskip("h5py", reason="extra [hdf5] (h5py) is not installed")
pa = pytest.importorskip("pyarrow", reason="extra [lerobot] (pyarrow) is not installed")
pq = pytest.importorskip("pyarrow.parquet", reason="extra [lerobot] (pyarrow) is not installed")

from torchrl_extoken.envs import (  # noqa: E402
    DemoFileError,
    StateLayout,
    demos_from_hdf5,
    demos_from_lerobot,
)

LAYOUT = StateLayout(ee=slice(0, 3), gripper=slice(3, 4))
STATE_KEYS = ["ee_pos", ("gripper_states", slice(0, 1))]
T = 5


def _random_bytes(path: Path, size: int = 512) -> None:
    path.write_bytes(np.random.default_rng(1).integers(0, 256, size, np.uint8).tobytes())


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


# ----------------------------------------------------------------------------- HDF5
def _good_demo():
    return {"actions": np.zeros((T, 7)), "obs/ee_pos": np.zeros((T, 3)),
            "obs/gripper_states": np.zeros((T, 2)), "rewards": np.eye(T)[-1]}


def _write_hdf5(file: Path, demos: list[dict], attrs: list[dict] | None = None) -> None:
    with h5py.File(file, "w") as f:
        data = f.create_group("data")
        for i, entries in enumerate(demos):
            demo = data.create_group(f"demo_{i}")
            for key, value in entries.items():
                if value is not None:
                    demo[key] = value
            for name, value in (attrs[i] if attrs else {}).items():
                demo.attrs[name] = value


def _demo_with(**changes):
    """The good demo with entries replaced (``None``: removed); ``__`` stands for ``/``."""
    return {**_good_demo(), **{k.replace("__", "/"): v for k, v in changes.items()}}


def _nan_at(shape, step):
    value = np.zeros(shape)
    value[step] = NAN
    return value


#: (id, how the file is made, the key the error must name, a fragment of the problem)
HDF5_CASES = [
    ("missing-obs-key", lambda f: _write_hdf5(f, [_demo_with(obs__gripper_states=None)]),
     "data/demo_0/obs/gripper_states", "is missing"),
    ("missing-action-key", lambda f: _write_hdf5(f, [_demo_with(actions=None)]),
     "data/demo_0/actions", "is missing"),
    ("missing-obs-group", lambda f: _write_hdf5(
        f, [{"actions": np.zeros((T, 7))}]), "data/demo_0/obs", "is missing"),
    ("missing-data-group", lambda f: h5py.File(f, "w").close(), "data", "is missing"),
    ("obs-not-a-group", lambda f: _write_hdf5(f, [{"actions": np.zeros((T, 7)),
                                                   "obs": np.zeros((T, 3))}]),
     "data/demo_0/obs", "expected a group"),
    ("data-not-a-group", lambda f: _h5_dataset_at(f, "data"), "data", "expected a group"),
    ("action-length", lambda f: _write_hdf5(f, [_demo_with(actions=np.zeros((T - 1, 7)))]),
     "data/demo_0/actions", f"has {T - 1} steps"),
    ("obs-length", lambda f: _write_hdf5(f, [_demo_with(obs__gripper_states=np.zeros((T + 1, 2)))]),
     "data/demo_0/obs/gripper_states", f"has {T + 1} steps"),
    ("nan-action", lambda f: _write_hdf5(f, [_demo_with(actions=_nan_at((T, 7), 2))]),
     "data/demo_0/actions", "non-finite value (NaN or inf) at step 2"),
    ("inf-state", lambda f: _write_hdf5(f, [_demo_with(obs__ee_pos=np.full((T, 3), np.inf))]),
     "data/demo_0/obs/ee_pos", "non-finite"),
    ("nan-reward", lambda f: _write_hdf5(f, [_demo_with(rewards=np.full(T, NAN))]),
     "data/demo_0/rewards", "non-finite"),
    ("text-action", lambda f: _write_hdf5(f, [_demo_with(actions=np.array([b"up"] * T))]),
     "data/demo_0/actions", "expected numbers"),
    ("action-3d", lambda f: _write_hdf5(f, [_demo_with(actions=np.zeros((T, 7, 2)))]),
     "data/demo_0/actions", "[T, d]"),
    ("zero-steps", lambda f: _write_hdf5(f, [{"actions": np.zeros((0, 7)),
                                              "obs/ee_pos": np.zeros((0, 3)),
                                              "obs/gripper_states": np.zeros((0, 2))}]),
     "data/demo_0/", "T >= 1"),
    ("one-step", lambda f: _write_hdf5(f, [{"actions": np.zeros((1, 7)),
                                            "obs/ee_pos": np.zeros((1, 3)),
                                            "obs/gripper_states": np.zeros((1, 2))}]),
     "data/demo_0", "has 1 step"),
    ("no-demos", lambda f: _write_hdf5(f, []), "data", "no demo_<i> group"),
    ("action-width-differs", lambda f: _write_hdf5(
        f, [_good_demo(), _demo_with(actions=np.zeros((T, 6)))]),
     "data/demo_1/actions", "width 6"),
    ("state-width-differs", lambda f: _write_hdf5(
        f, [_good_demo(), _demo_with(obs__ee_pos=np.zeros((T, 2)))]),
     "data/demo_1/obs", "width 3"),
    ("mode-text", lambda f: _write_hdf5(f, [_good_demo()], [{"mode": "reach"}]),
     "data/demo_0/@mode", "'reach'"),
    ("mode-float", lambda f: _write_hdf5(f, [_good_demo()], [{"mode": 1.5}]),
     "data/demo_0/@mode", "1.5"),
    ("zero-byte-file", lambda f: f.write_bytes(b""), "/", "not a readable HDF5 file"),
    ("random-bytes", _random_bytes, "/", "not a readable HDF5 file"),
    ("truncated", lambda f: (_write_hdf5(f, [_good_demo()] * 3), _truncate(f)), "/",
     "truncated"),
    ("a-json-file", lambda f: f.write_text(json.dumps({"data": {"demo_0": {}}})), "/",
     "not a readable HDF5 file"),
]


def _h5_dataset_at(file: Path, key: str) -> None:
    with h5py.File(file, "w") as f:
        f[key] = np.zeros(3)


@pytest.mark.parametrize("make, key, problem", [c[1:] for c in HDF5_CASES],
                         ids=[c[0] for c in HDF5_CASES])
def test_hdf5_file_faults(tmp_path, make, key, problem):
    file = tmp_path / "bad_demo.hdf5"
    make(file)
    case = Fault(key, None, (str(file), f": {key}", problem), error=DemoFileError)
    expect_fault("file: demos_from_hdf5", case,
                 lambda: demos_from_hdf5(file, LAYOUT, state_keys=STATE_KEYS))


def test_hdf5_image_faults(tmp_path):
    file = tmp_path / "img_demo.hdf5"
    frames = np.zeros((T, 8, 8, 3), np.float32)  # not uint8
    _write_hdf5(file, [_demo_with(obs__agentview_rgb=frames)])
    for image_key, problem in (("agentview_rgb", "uint8"), ("eye_in_hand_rgb", "is missing")):
        case = Fault(image_key, None, (str(file), f"data/demo_0/obs/{image_key}", problem),
                     error=DemoFileError)
        expect_fault("file: demos_from_hdf5", case, lambda key=image_key: demos_from_hdf5(
            file, LAYOUT, state_keys=STATE_KEYS, image_key=key))


def test_hdf5_width_differs_across_files_names_the_second(tmp_path):
    first, second = tmp_path / "a_demo.hdf5", tmp_path / "b_demo.hdf5"
    _write_hdf5(first, [_good_demo()])
    _write_hdf5(second, [_demo_with(actions=np.zeros((T, 4)))])
    case = Fault("across-files", None, (str(second), "data/demo_0/actions", str(first)),
                 error=DemoFileError)
    expect_fault("file: demos_from_hdf5", case,
                 lambda: demos_from_hdf5([first, second], LAYOUT, state_keys=STATE_KEYS))


# ----------------------------------------------------------------------------- LeRobot
def _frames(n=4, **columns):
    base = {"episode_index": [0] * n, "frame_index": list(range(n)), "task_index": [0] * n,
            "observation.state": [[0.0] * 4] * n, "action": [[0.0] * 3] * n}
    return {k: v for k, v in {**base, **columns}.items() if v is not None}


def _write_lerobot(root: Path, *tables, info=None, tasks="jsonl") -> list[Path]:
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "data").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info or {"codebase_version": "v3.0"}))
    if tasks == "jsonl":
        (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "t"}))
    elif tasks == "parquet":
        pq.write_table(pa.table({"task_index": [0], "task": ["t"]}),
                       root / "meta" / "tasks.parquet")
    files = []
    for i, table in enumerate(tables or [_frames()]):
        files.append(root / "data" / f"file-{i:03d}.parquet")
        pq.write_table(pa.table(table), files[-1])
    return files


def _with(path_of, damage):
    """A maker: a good dataset, then ``damage`` applied to the file ``path_of(root)``."""
    def make(root):
        _write_lerobot(root, tasks="parquet" if "tasks.parquet" in str(path_of(root)) else "jsonl")
        damage(path_of(root))
    return make


INFO = lambda root: root / "meta" / "info.json"  # noqa: E731
PARQUET = lambda root: root / "data" / "file-000.parquet"  # noqa: E731
EMPTY_LISTS = {"observation.state": pa.array([], pa.list_(pa.float64())),
               "action": pa.array([], pa.list_(pa.float64()))}

#: (id, how the folder is made, the file the error must name (relative), key, problem)
LEROBOT_CASES = [
    ("info-missing", lambda r: _write_lerobot(r) and INFO(r).unlink(), "meta/info.json",
     "meta/info.json", "is missing"),
    ("info-random-bytes", _with(INFO, _random_bytes), "meta/info.json", "meta/info.json",
     "not a JSON object"),
    ("info-truncated", _with(INFO, _truncate), "meta/info.json", "meta/info.json",
     "not a JSON object"),
    ("info-empty", _with(INFO, lambda p: p.write_text("")), "meta/info.json",
     "meta/info.json", "not a JSON object"),
    ("info-a-list", _with(INFO, lambda p: p.write_text("[1, 2]")), "meta/info.json",
     "meta/info.json", "not a JSON object"),
    ("no-parquet", lambda r: _write_lerobot(r) and PARQUET(r).unlink(), "data",
     "*.parquet", "no parquet file"),
    ("parquet-random-bytes", _with(PARQUET, _random_bytes), "data/file-000.parquet",
     "(parquet)", "not a readable parquet file"),
    ("parquet-truncated", _with(PARQUET, _truncate), "data/file-000.parquet", "(parquet)",
     "not a readable parquet file"),
    ("parquet-zero-bytes", _with(PARQUET, lambda p: p.write_bytes(b"")),
     "data/file-000.parquet", "(parquet)", "not a readable parquet file"),
    ("missing-action", lambda r: _write_lerobot(r, _frames(action=None)),
     "data/file-000.parquet", "action", "is missing"),
    ("missing-state", lambda r: _write_lerobot(r, _frames(**{"observation.state": None})),
     "data/file-000.parquet", "observation.state", "is missing"),
    ("missing-episode-index", lambda r: _write_lerobot(r, _frames(episode_index=None)),
     "data/file-000.parquet", "episode_index", "is missing"),
    ("nan-action", lambda r: _write_lerobot(r, _frames(action=[[0.0] * 3, [0.0] * 3,
                                                             [NAN] * 3, [0.0] * 3])),
     "data/file-000.parquet", "episode 0: action", "non-finite value (NaN or inf) at step 2"),
    ("ragged-state", lambda r: _write_lerobot(r, _frames(**{"observation.state": [
        [0.0] * 4, [0.0] * 4, [0.0] * 3, [0.0] * 4]})),
     "data/file-000.parquet", "episode 0: observation.state", "different lengths"),
    ("frame-gap", lambda r: _write_lerobot(r, _frames(frame_index=[0, 1, 3, 4])),
     "data/file-000.parquet", "episode 0: frame_index", "missing or repeated frame"),
    ("frame-repeated", lambda r: _write_lerobot(r, _frames(frame_index=[0, 1, 1, 2])),
     "data/file-000.parquet", "episode 0: frame_index", "missing or repeated frame"),
    ("one-frame", lambda r: _write_lerobot(r, _frames(n=1)), "data/file-000.parquet",
     "episode 0", "has 1 step"),
    ("no-frames", lambda r: _write_lerobot(r, {**{k: [] for k in ("episode_index",
                                                                    "frame_index",
                                                                    "task_index")},
                                              **EMPTY_LISTS}),
     "data/file-000.parquet", "data", "holds no frame"),
    ("task-index-null", lambda r: _write_lerobot(r, _frames(task_index=[0, None, 0, 0])),
     "data/file-000.parquet", "task_index", "None"),
    ("task-index-negative", lambda r: _write_lerobot(r, _frames(task_index=[-1] * 4)),
     "data/file-000.parquet", "task_index", "-1"),
    ("episode-index-float", lambda r: _write_lerobot(r, _frames(episode_index=[0.5] * 4)),
     "data/file-000.parquet", "episode_index", "0.5"),
    ("task-unnamed", lambda r: _write_lerobot(r, _frames(task_index=[1] * 4)), "meta",
     "tasks", "task_index [1]"),
    ("tasks-jsonl-bad-line", lambda r: _write_lerobot(r) and (r / "meta" / "tasks.jsonl")
     .write_text('{"task_index": 0, "task": "t"}\n{"task_index": '),
     "meta/tasks.jsonl", "line 2", "not a JSON object"),
    ("tasks-jsonl-no-task", lambda r: _write_lerobot(r) and (r / "meta" / "tasks.jsonl")
     .write_text('{"index": 0}'), "meta/tasks.jsonl", "line 1", "'task_index'"),
    ("tasks-jsonl-random-bytes", _with(lambda r: r / "meta" / "tasks.jsonl", _random_bytes),
     "meta/tasks.jsonl", "meta/tasks.jsonl", "not UTF-8"),
    ("tasks-parquet-random-bytes", _with(lambda r: r / "meta" / "tasks.parquet",
                                         _random_bytes),
     "meta/tasks.parquet", "(parquet)", "not a readable parquet file"),
    ("tasks-parquet-no-index", lambda r: _write_lerobot(r, tasks=None) and pq.write_table(
        pa.table({"task": ["t"]}), r / "meta" / "tasks.parquet"),
     "meta/tasks.parquet", "task_index", "is missing"),
    ("action-width-across-files", lambda r: _write_lerobot(
        r, _frames(), _frames(episode_index=[1] * 4, action=[[0.0] * 2] * 4)),
     "data/file-001.parquet", "episode 1: action", "width 2"),
]


@pytest.mark.parametrize("make, where, key, problem", [c[1:] for c in LEROBOT_CASES],
                         ids=[c[0] for c in LEROBOT_CASES])
def test_lerobot_dataset_faults(tmp_path, make, where, key, problem):
    root = tmp_path / "ds"
    make(root)
    case = Fault(key, None, (str(root / where), f": {key}", problem), error=DemoFileError)
    expect_fault("file: demos_from_lerobot", case, lambda: demos_from_lerobot(root, LAYOUT))
