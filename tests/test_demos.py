"""Demo datasets: contents, memmap round trip, atomic writes, determinism, bad input."""

import json

import numpy as np
import pytest
import torch
from tensordict.memmap import MemoryMappedTensor

from torchrl_extoken.envs import generate_demos, get_suite, load_demos
from torchrl_extoken.envs.dataset import FORMAT_VERSION, DemoDataset
from torchrl_extoken.envs.suite.demos import format_success_table, main
from torchrl_extoken.envs.suite.suites import init_states


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "object"
    return generate_demos("object", demos_per_task=4, seed=0, path=path, progress=False)


def test_contents_follow_the_contract(demos):
    suite = get_suite("object")
    n, t1 = len(suite.tasks) * 4, suite.max_steps + 1
    td = demos.td
    assert td.batch_size == (n,)
    assert td["steps"].batch_size == (n, t1)
    assert td["steps", "observation", "state"].shape == (n, t1, 31)
    assert td["steps", "action"].shape == (n, t1, 4)
    assert td["steps", "object_pos"].shape == (n, t1, 4, 3)
    assert td["success"].all()
    # the mask covers exactly the observed steps, 0..length
    assert (td["steps", "mask"].sum(-1) == td["length"] + 1).all()
    # actions stay in the action box and the recorded ee path is the state's
    assert td["steps", "action"].abs().max() <= 1.0
    torch.testing.assert_close(td["steps", "ee_pos"], td["steps", "observation", "state"][..., :3])
    for i in range(len(demos)):
        task = int(td["task_id"][i])
        assert demos.instruction(i) == suite.tasks[task].instruction
        assert demos.mode_name(i) in suite.tasks[task].modes
    assert set(td["mode"].tolist()) == {0, 1, 2}


def test_loaded_lazily_from_memmap(demos):
    again = load_demos(demos.path)
    assert isinstance(again.td["steps", "observation", "state"], MemoryMappedTensor)
    assert again.meta == demos.meta
    assert torch.equal(again.td["mode"], demos.td["mode"])


def test_same_seed_same_dataset():
    a = generate_demos("spatial", 2, seed=3, progress=False, tasks=[0, 1])
    b = generate_demos("spatial", 2, seed=3, progress=False, tasks=[0, 1])
    c = generate_demos("spatial", 2, seed=4, progress=False, tasks=[0, 1])
    assert (a.td == b.td).all()
    assert not torch.equal(a.td["steps", "action"], c.td["steps", "action"])


def test_save_is_atomic(tmp_path, demos):
    target = tmp_path / "ds"
    bad = DemoDataset(demos.td, {**demos.meta, "oops": object()})  # not JSON-serialisable
    with pytest.raises(TypeError):
        bad.save(target)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # no temp folder left behind
    good = demos.save(target)
    assert len(good) == len(demos)


def test_cli_writes_dataset_and_prints_table(tmp_path, capsys):
    main(["--suite", "goal", "--demos-per-task", "1", "--out", str(tmp_path / "g")])
    out = capsys.readouterr().out
    assert "| task | mode |" in out
    assert f"wrote {len(get_suite('goal').tasks)} demos" in out
    assert load_demos(tmp_path / "g").meta["suite"] == "goal"
    assert "| red_cube_on_plate |" in format_success_table(load_demos(tmp_path / "g"))


def test_bad_input(tmp_path, demos):
    with pytest.raises(ValueError, match="demos_per_task must be >= 1, got 0"):
        generate_demos("spatial", 0)
    with pytest.raises(ValueError, match="Task id 99 out of range"):
        generate_demos("spatial", 1, tasks=[99])
    with pytest.raises(ValueError, match="Unknown suite 'libero_90'"):
        generate_demos("libero_90", 1)
    with pytest.raises(FileNotFoundError, match="No demo dataset"):
        load_demos(tmp_path / "missing")
    copy = demos.save(tmp_path / "v")
    meta = json.loads((copy.path / "meta.json").read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (copy.path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format_version"):
        load_demos(copy.path)


def test_all_modes_from_the_same_init_states():
    """modes='all': every feasible mode of init state 0, then of init state 1, ..."""
    ds = generate_demos("spatial", demos_per_task=9, tasks=[0], modes="all", progress=False)
    lay, var = init_states("spatial", 0, "train")
    task = get_suite("spatial").tasks[0]
    expected = [(i, int(m)) for i in range(50)
                for m in np.flatnonzero(task.feasible_modes(lay[i], var[i]))][:9]
    assert list(zip(ds.td["init_id"].tolist(), ds.td["mode"].tolist())) == expected
    assert ds.meta["modes"] == "all" and bool(ds.td["success"].float().mean() > 0.7)
    with pytest.raises(ValueError, match="Unknown modes 'every'; expected one of"):
        generate_demos("spatial", 2, tasks=[0], modes="every", progress=False)
