"""Demos from users' files: robomimic / LIBERO HDF5 and LeRobot datasets.

The embedded experts' demos are written out in each real layout (h5py, pyarrow, as
LIBERO's ``create_dataset.py`` and LeRobot v3.0 write them), read back, and must give the
same states, actions and tokens as the demos they came from. Bad files raise an error
naming the file and the key.
"""

from __future__ import annotations

import json
import pickle
import sys

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py", reason="extra [hdf5] (h5py) is not installed")
pa = pytest.importorskip("pyarrow", reason="extra [lerobot] (pyarrow) is not installed")
pq = pytest.importorskip("pyarrow.parquet", reason="extra [lerobot] (pyarrow) is not installed")

from torchrl_extoken.envs import (  # noqa: E402
    SUITE_STATE_LAYOUT,
    DemoFileError,
    StateLayout,
    demos_from_hdf5,
    demos_from_lerobot,
    demos_to_hdf5,
    demos_to_lerobot,
    generate_demos,
)
from torchrl_extoken.recipes import make_warmup  # noqa: E402
from torchrl_extoken.tokens import fit_tokens  # noqa: E402

# the state split into named observation keys, as a file would hold it
KEYS = {"ee_pos": slice(0, 3), "gripper_states": slice(3, 4), "object_states": slice(4, 31)}
TASKS = [0, 1]


@pytest.fixture(scope="module")
def demos():
    return generate_demos("spatial", 8, tasks=TASKS, progress=False)


def write_hdf5(ds, folder, *, next_obs: bool) -> list:
    """One file per task in LIBERO's layout or, with ``next_obs``, robomimic's."""
    return demos_to_hdf5(ds, folder, obs_keys=KEYS, next_obs=next_obs)


def write_lerobot(ds, root, *, files: int = 2):
    """A LeRobot v3.0 folder, the frames over two parquet files."""
    return demos_to_lerobot(ds, root, files=files)


def read_hdf5(files, **kw):
    return demos_from_hdf5(files, SUITE_STATE_LAYOUT, state_keys=list(KEYS), **kw)


def _assert_same_demos(read, ds):
    assert read.td["task_id"].tolist() == ds.td["task_id"].tolist()
    assert torch.equal(read.td["length"], ds.td["length"])
    assert torch.equal(read.td["mode"], ds.td["mode"])
    assert torch.equal(read.td["steps", "mask"], ds.td["steps", "mask"])
    valid = ds.td["steps", "mask"]  # the padding differs: the experts' is zeros
    for key in (("observation", "state"), "ee_pos", "gripper", "object_pos"):
        assert torch.equal(read.td["steps", key][valid], ds.td["steps", key][valid]), key
    mask = valid.clone()
    mask[torch.arange(len(ds)), ds.td["length"]] = False  # the step after the last action
    assert torch.equal(read.td["steps", "action"][mask], ds.td["steps", "action"][mask])
    # the same tokens: the same labels, demo for demo
    assert torch.equal(torch.as_tensor(fit_tokens(read, K=3).labels),
                       torch.as_tensor(fit_tokens(ds, K=3).labels))


@pytest.mark.parametrize("next_obs", [False, True], ids=["libero", "robomimic"])
def test_hdf5_round_trip_gives_the_same_demos_and_tokens(demos, tmp_path, next_obs):
    files = write_hdf5(demos, tmp_path, next_obs=next_obs)
    read = read_hdf5(files, max_steps=demos.meta["max_steps"])
    _assert_same_demos(read, demos)
    assert read.meta["task_names"] == [demos.meta["task_names"][t] for t in TASKS]
    assert read.meta["instructions"] == [demos.meta["instructions"][t] for t in TASKS]
    assert read.meta["source"]["files"][0]["env_name"] == "spatial"
    assert read.meta["modes"] == "given"


def test_lerobot_round_trip_gives_the_same_demos_and_tokens(demos, tmp_path):
    write_lerobot(demos, tmp_path / "ds")
    read = demos_from_lerobot(tmp_path / "ds", SUITE_STATE_LAYOUT, mode_key="mode",
                              max_steps=demos.meta["max_steps"])
    _assert_same_demos(read, demos)
    assert read.meta["instructions"] == [demos.meta["instructions"][t] for t in TASKS]
    assert read.meta["source"]["codebase_version"] == "v3.0"
    # the grouping given by the user instead of the file's task_index
    regrouped = demos_from_lerobot(tmp_path / "ds", SUITE_STATE_LAYOUT, task_ids=dict.fromkeys(
        range(len(demos)), 0), task_names=["all"])
    assert set(regrouped.td["task_id"].tolist()) == {0}


def test_file_demos_feed_the_warmup_and_keep_images(demos, tmp_path):
    files = write_hdf5(demos, tmp_path, next_obs=False)
    with h5py.File(files[0], "a") as f:
        for name in f["data"]:
            n = f[f"data/{name}/actions"].shape[0]
            f[f"data/{name}/obs/agentview_rgb"] = np.full((n, 8, 8, 3), 7, np.uint8)
    read = read_hdf5(files[:1], image_key="agentview_rgb", path=tmp_path / "saved")
    assert read.td["steps", "observation", "image"].shape[2:] == (3, 8, 8)
    assert read.path == tmp_path / "saved" and read.meta["render"]
    book = fit_tokens(read, K=2)
    run = make_warmup(read, book, chunk_size=4, steps=2, instruction="task_id",
                      demos_used="all", decoding="mean", progress=False, seed=0)
    assert set(run.policies) >= {"extoken"}


def test_proprioception_only_layout_reads_a_column_range(tmp_path):
    file = tmp_path / "task_demo.hdf5"
    with h5py.File(file, "w") as f:
        demo = f.create_group("data/demo_0")
        demo["actions"] = np.ones((6, 7))
        demo["obs/ee_pos"] = np.arange(18.0).reshape(6, 3)
        demo["obs/gripper_states"] = np.stack([np.arange(6.0), -np.arange(6.0)], 1)
    ds = demos_from_hdf5(file, StateLayout(ee=slice(0, 3), gripper=slice(3, 4)),
                         state_keys=["ee_pos", ("gripper_states", slice(0, 1))])
    assert ds.td["steps", "gripper"][0, :6, 0].tolist() == list(range(6))
    assert ds.td["steps", "object_pos"].shape[2] == 1  # no object: the end effector stands in


def _one_demo(file, **entries):
    with h5py.File(file, "w") as f:
        data = f.create_group("data")
        if entries:
            demo = data.create_group("demo_0")
            for key, value in entries.items():
                demo[key.replace("__", "/")] = value


GOOD = {"actions": np.zeros((5, 7)), "obs__ee_pos": np.zeros((5, 3)),
        "obs__gripper_states": np.zeros((5, 2))}
PROPRIO = StateLayout(ee=slice(0, 3), gripper=slice(3, 4))


@pytest.mark.parametrize("entries, match", [
    ({**GOOD, "obs__gripper_states": None}, r"data/demo_0/obs/gripper_states: is missing"),
    ({**GOOD, "actions": None}, r"data/demo_0/actions: is missing"),
    ({**GOOD, "actions": np.zeros((4, 7))}, r"data/demo_0/actions: has 4 steps, the "
                                            r"observations 5"),
    ({**GOOD, "obs__gripper_states": np.zeros((6, 2))}, r"data/demo_0/obs/gripper_states: "
                                                        r"has 6 steps"),
    ({**GOOD, "actions": np.where(np.arange(5)[:, None] == 2, np.nan, np.zeros((5, 7)))},
     r"data/demo_0/actions: holds a non-finite value \(NaN or inf\) at step 2"),
    ({}, r"data: holds no demo_<i> group \(an empty file\)"),
], ids=["missing_obs_key", "missing_action_key", "lengths", "obs_lengths", "nan_action", "empty"])
def test_bad_hdf5_files_name_the_file_and_the_key(tmp_path, entries, match):
    file = tmp_path / "bad_demo.hdf5"
    _one_demo(file, **{k: v for k, v in entries.items() if v is not None})
    with pytest.raises(DemoFileError, match=match) as err:
        demos_from_hdf5(file, PROPRIO, state_keys=["ee_pos", ("gripper_states", slice(0, 1))])
    assert str(file) in str(err.value)


def test_bad_hdf5_arguments_are_named(tmp_path):
    file = tmp_path / "x.hdf5"
    with h5py.File(file, "w") as f:
        f.create_group("other")
    with pytest.raises(DemoFileError, match=r"x.hdf5: data: is missing: not a robomimic"):
        demos_from_hdf5(file, PROPRIO, state_keys=["ee_pos"])
    with pytest.raises(FileNotFoundError, match="nope.hdf5: no such HDF5 demo file"):
        demos_from_hdf5(tmp_path / "nope.hdf5", PROPRIO, state_keys=["ee_pos"])
    with pytest.raises(ValueError, match="task_ids must give one task id >= 0 per file"):
        demos_from_hdf5([file], PROPRIO, state_keys=["ee_pos"], task_ids=[0, 1])
    with pytest.raises(TypeError, match=r"state_keys entries must be a key or \(key, slice\)"):
        demos_from_hdf5([file], PROPRIO, state_keys=[("ee_pos", 3)])


def _lerobot_frames(root, **columns):
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "data").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0"}))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "t"}))
    base = {"episode_index": [0] * 4, "frame_index": [0, 1, 2, 3], "task_index": [0] * 4,
            "observation.state": [[0.0] * 4] * 4, "action": [[0.0] * 3] * 4}
    table = {k: v for k, v in {**base, **columns}.items() if v is not None}
    pq.write_table(pa.table(table), root / "data" / "file-000.parquet")
    return root / "data" / "file-000.parquet"


@pytest.mark.parametrize("columns, match", [
    ({"action": None}, r"file-000.parquet: action: is missing"),
    ({"action": [[0.0] * 3, [0.0] * 3, [float("nan")] * 3, [0.0] * 3]},
     r"file-000.parquet: episode 0: action: holds a non-finite value \(NaN or inf\) at step 2"),
    ({"frame_index": [0, 1, 3, 4]}, r"episode 0: frame_index: runs \[0, 1, 3, 4\]"),
    ({"observation.state": [[0.0] * 4, [0.0] * 4, [0.0] * 3, [0.0] * 4]},
     r"episode 0: observation.state: holds vectors of different lengths"),
    ({k: [] for k in ("episode_index", "frame_index", "task_index")}
     | {"observation.state": pa.array([], pa.list_(pa.float64())),
        "action": pa.array([], pa.list_(pa.float64()))},
     r"file-000.parquet: data: holds no frame: an empty dataset"),
], ids=["missing_key", "nan_action", "frame_gap", "ragged_state", "empty"])
def test_bad_lerobot_datasets_name_the_file_and_the_key(tmp_path, columns, match):
    _lerobot_frames(tmp_path / "ds", **columns)
    with pytest.raises(DemoFileError, match=match):
        demos_from_lerobot(tmp_path / "ds", PROPRIO)


def test_bad_lerobot_folders_are_named(tmp_path):
    with pytest.raises(DemoFileError, match=r"meta/info.json: is missing: not a LeRobot"):
        demos_from_lerobot(tmp_path, PROPRIO)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text("{}")
    with pytest.raises(DemoFileError, match=r"\*.parquet: no parquet file: an empty dataset"):
        demos_from_lerobot(tmp_path, PROPRIO)
    _lerobot_frames(tmp_path / "ds")
    with pytest.raises(ValueError, match="task_ids was given: give task_names"):
        demos_from_lerobot(tmp_path / "ds", PROPRIO, task_ids={0: 0})


def test_nothing_is_unpickled_on_load(demos, tmp_path, monkeypatch):
    files = write_hdf5(demos, tmp_path, next_obs=False)
    write_lerobot(demos, tmp_path / "ds")

    def refuse(*args, **kwargs):
        raise AssertionError("a demo file reader unpickled something")

    for module, name in ((pickle, "load"), (pickle, "loads"), (torch, "load"), (np, "load")):
        monkeypatch.setattr(module, name, refuse)
    assert len(read_hdf5(files)) == len(demos)
    assert len(demos_from_lerobot(tmp_path / "ds", SUITE_STATE_LAYOUT)) == len(demos)


@pytest.mark.parametrize("reader, module, extra", [
    (demos_from_hdf5, "h5py", "hdf5"), (demos_from_lerobot, "pyarrow.parquet", "lerobot")])
def test_a_missing_extra_is_named(tmp_path, monkeypatch, reader, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # what an uninstalled package looks like
    with pytest.raises(ImportError, match=rf"needs {module}.*torchrl-extoken\[{extra}\]"):
        reader(tmp_path, PROPRIO, state_keys=["ee_pos"])


@pytest.mark.slow
def test_prepare_rl_takes_demos_read_from_files(demos, tmp_path):
    from torchrl_extoken.recipes import prepare_rl

    files = write_hdf5(demos, tmp_path, next_obs=False)
    read = read_hdf5(files, task_ids=TASKS, task_names=demos.meta["task_names"],
                     name="spatial")
    start = prepare_rl("spatial", demos=read, K=3, warmup_steps=3, selector_warmup_steps=2,
                       progress=False)
    assert start.demos is read and start.book.K == 3
    assert start.warmup.policies["extoken"].net.state_dim == demos.meta["state_dim"]
