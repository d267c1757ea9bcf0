"""No code runs from a file, and a damaged file is refused at load, naming it.

Every loader of the library gets, in the place it reads: a file that carries code (a
pickle whose ``__reduce__`` creates a marker file), and truncated, empty, random-byte and
right-format-wrong-content versions of its files. Each must raise a clear error that names
the file, and the marker must never appear. A source scan holds the rule for new code:
no ``pickle.load``, no ``allow_pickle=True``, no ``torch.load`` without
``weights_only=True``, no ``eval`` / ``exec``, no TorchRL/tensordict loader that unpickles.
"""

from __future__ import annotations

import ast
import json
import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from fault_battery import Fault, expect_fault
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyMemmapStorage, ReplayBuffer

from torchrl_extoken.checkpoint import load_checkpoint, save_checkpoint
from torchrl_extoken.envs import generate_demos, load_demos
from torchrl_extoken.manifest import MANIFEST, BadDumpError, write_manifest
from torchrl_extoken.recipes.cells import load_cells
from torchrl_extoken.tokens import TokenBook, fit_tokens
from torchrl_extoken.training.recap_data import RecapDataset

ROOT = Path(__file__).resolve().parents[2]
_STATE, _ACTION = ("observation", "state"), "action"


class _Payload:
    """Unpickling it opens (creates) the marker file: the proof that code ran."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def marker(tmp_path):
    path = tmp_path / "CODE_RAN"
    yield path
    assert not path.exists(), "a planted pickle ran its code on load"


def _evil_bytes(marker: Path) -> bytes:
    return pickle.dumps(_Payload(marker))


#: the battery's surface of each test here, by a word of its name (the first that matches)
_SURFACES = (("recap", "file: RECAP dump"), ("demo", "file: demo dataset"),
             ("book", "file: token book"), ("checkpoint", "file: checkpoint"),
             ("cell", "file: cell record"))


def _refused(load, *names, error=(ValueError, FileNotFoundError), surface=None):
    """Runs ``load``; it must raise ``error`` with a message that names each of ``names``.

    The case is tallied under ``surface`` (default: from the test's name); returns the error.
    """
    test = os.environ.get("PYTEST_CURRENT_TEST", "")
    surface = surface or next((s for word, s in _SURFACES if word in test), "file: other")
    raised = []

    def call():
        try:
            load()
        except Exception as err:
            raised.append(err)
            raise

    expect_fault(surface, Fault(test, None, tuple(map(str, names)), error=error), call)
    return raised[0]


# --- the files -----------------------------------------------------------------------------

def _rows(n: int = 30) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict({
        _STATE: torch.randn(n, 5, generator=g), "task_id": torch.zeros(n, 1, dtype=torch.long),
        "exploration_token": torch.full((n, 1), -1), _ACTION: torch.randn(n, 4, 2, generator=g),
        "action_is_pad": torch.zeros(n, 4, dtype=torch.bool),
        "success": torch.ones(n, dtype=torch.bool),
        "steps_to_end": torch.arange(n), "success_to_go": torch.rand(n, generator=g),
        "episode": torch.arange(n) // 10, "iteration": torch.zeros(n, dtype=torch.long),
        "source": torch.zeros(n, dtype=torch.long), "advantage": torch.zeros(n),
        "advantage_indicator": torch.full((n, 1), -1),
    }, batch_size=[n])


@pytest.fixture
def recap_dump(tmp_path):
    ds = RecapDataset(64, gamma=0.9, scratch_dir=tmp_path / "scratch")
    ds.add(_rows())
    return ds.save(tmp_path / "dataset-0001")


@pytest.fixture(scope="module")
def demo_source(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "spatial"
    generate_demos("spatial", demos_per_task=4, tasks=[0], progress=False, path=path)
    return path


@pytest.fixture
def demo_dir(demo_source, tmp_path):
    return Path(shutil.copytree(demo_source, tmp_path / "spatial"))


@pytest.fixture
def checkpoint_file(tmp_path):
    net = nn.Linear(3, 2)
    return save_checkpoint(tmp_path / "ckpt.pt", step=3, modules={"policy": net},
                           extra={"note": "x"})


@pytest.fixture(scope="module")
def book_file(tmp_path_factory, demo_source):
    book = fit_tokens(load_demos(demo_source), K=2, seed=0)
    return book.save(tmp_path_factory.mktemp("book") / "book.pt")


def _cell_dir(tmp_path) -> Path:
    cells = tmp_path / "results" / "bench" / "cells"
    cells.mkdir(parents=True)
    return cells


def _plant_non_tensor(folder: Path, marker: Path) -> None:
    """Adds a non-tensor entry whose ``other.pickle`` carries code, as tensordict writes it."""
    entry = folder / "note"
    entry.mkdir()
    (entry / "meta.json").write_text(json.dumps(
        {"_type": "<class 'tensordict.tensorclass.NonTensorData'>"}))
    (entry / "other.pickle").write_bytes(_evil_bytes(marker))
    meta = json.loads((folder / "meta.json").read_text())
    meta["note"] = {"type": "NonTensorData"}
    (folder / "meta.json").write_text(json.dumps(meta))


def _memmap_of(folder: Path, key: str = "state") -> Path:
    return next(p for p in sorted(folder.rglob(f"{key}.memmap")))


# --- files that carry code ---------------------------------------------------------------

def test_planted_non_tensor_entry_runs_code_under_tensordict(tmp_path, marker):
    """The plant is live: tensordict's own loader, trusting it, runs its code."""
    folder = tmp_path / "td"
    TensorDict({"a": torch.zeros(2)}, [2]).memmap(folder)
    _plant_non_tensor(folder, marker)
    try:
        TensorDict.load_memmap(folder, allow_pickle=True)
    except Exception:  # noqa: BLE001  the payload returns a file where a dict was due
        pass
    assert marker.exists()
    marker.unlink()


#: (file name, what torch.save plants, the loader, what its error says) of the .pt readers
_PT_LOADERS = {
    "checkpoint": ("ckpt.pt", lambda p: {"kind": "torchrl_extoken.checkpoint", "extra": p},
                   lambda path: load_checkpoint(path, restore_rng=False),
                   "not a readable checkpoint"),
    "token_book": ("book.pt", lambda p: {"centroids": p}, lambda path: TokenBook.load(path),
                   "not a readable TokenBook"),
}


@pytest.mark.parametrize("how", ["pickle", "torch.save"])
@pytest.mark.parametrize("reader", sorted(_PT_LOADERS))
def test_a_pt_file_with_code_is_refused(tmp_path, marker, how, reader):
    name, planted, load, message = _PT_LOADERS[reader]
    path = tmp_path / name
    if how == "pickle":
        path.write_bytes(_evil_bytes(marker))
    else:
        torch.save(planted(_Payload(marker)), path)
    _refused(lambda: load(path), path, message)


def test_recap_prefetch_pkl_is_never_read(recap_dump, marker):
    (recap_dump / "prefetch.pkl").write_bytes(_evil_bytes(marker))
    _refused(lambda: RecapDataset.load(recap_dump, 64, gamma=0.9), "prefetch.pkl")


def test_recap_dump_of_torchrl_layout_is_refused(tmp_path, marker):
    """A dump in TorchRL's ``ReplayBuffer.dumps`` layout (its ``prefetch.pkl`` included)."""
    buffer = ReplayBuffer(storage=LazyMemmapStorage(64, scratch_dir=str(tmp_path / "s")))
    buffer.extend(_rows())
    dump = tmp_path / "dataset-0001"
    buffer.dumps(str(dump))
    (dump / "prefetch.pkl").write_bytes(_evil_bytes(marker))
    (dump / "recap_dataset.json").write_text(json.dumps({"capacity": 64, "gamma": 0.9,
                                                         "rows": 30}))
    _refused(lambda: RecapDataset.load(dump, 64, gamma=0.9), dump, MANIFEST)


@pytest.mark.parametrize("remanifest", [False, True])
def test_recap_non_tensor_pickle_entry_is_refused(recap_dump, marker, remanifest):
    """With a rewritten manifest too: the reader, not only the checksums, refuses pickles."""
    _plant_non_tensor(recap_dump / "rows", marker)
    if remanifest:
        write_manifest(recap_dump, rows=30, what="RECAP dataset")
    err = _refused(lambda: RecapDataset.load(recap_dump, 64, gamma=0.9), recap_dump)
    assert isinstance(err, BadDumpError)
    assert ("pickle" in str(err)) if remanifest else ("does not list" in str(err))


@pytest.mark.parametrize("remanifest", [False, True, "legacy"])
def test_demo_non_tensor_pickle_entry_is_refused(demo_dir, marker, remanifest):
    _plant_non_tensor(demo_dir / "td", marker)
    if remanifest == "legacy":  # a dataset written before manifests
        (demo_dir / "td" / MANIFEST).unlink()
    elif remanifest:
        write_manifest(demo_dir / "td", rows=4, what="demo dataset")
    _refused(lambda: load_demos(demo_dir), demo_dir, error=BadDumpError)


def test_demo_tensorclass_type_is_not_imported(demo_dir, marker):
    """A ``meta.json`` naming a class to import is refused before anything is imported."""
    meta = json.loads((demo_dir / "td" / "meta.json").read_text())
    meta["_type"] = "os.system"
    (demo_dir / "td" / "meta.json").write_text(json.dumps(meta))
    write_manifest(demo_dir / "td", rows=4, what="demo dataset")
    _refused(lambda: load_demos(demo_dir), "os.system", error=BadDumpError)


def test_cell_record_with_code_is_refused(tmp_path, marker):
    path = _cell_dir(tmp_path) / "a.json"
    path.write_bytes(_evil_bytes(marker))
    _refused(lambda: load_cells(tmp_path / "results"), path, "not a readable cell record")


# --- damaged files ------------------------------------------------------------------------

def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _random(path: Path) -> None:
    size = max(path.stat().st_size, 64)
    path.write_bytes(torch.randint(0, 256, (size,), generator=torch.Generator().manual_seed(1),
                                   dtype=torch.uint8).numpy().tobytes())


def _nan(path: Path) -> None:
    """Right format, wrong contents: the same size of float32 NaNs."""
    n = path.stat().st_size // 4
    path.write_bytes(torch.full((n,), float("nan")).numpy().tobytes())


DAMAGE = {"truncated": _truncate, "empty": _empty, "random": _random, "nan": _nan}


@pytest.mark.parametrize("damage", DAMAGE)
@pytest.mark.parametrize("target", ["state", MANIFEST, "recap_dataset.json", "meta.json"])
def test_damaged_recap_dump_is_refused(recap_dump, damage, target):
    path = (recap_dump / target if target in (MANIFEST, "recap_dataset.json")
            else recap_dump / "rows" / "meta.json" if target == "meta.json"
            else _memmap_of(recap_dump / "rows"))
    DAMAGE[damage](path)
    _refused(lambda: RecapDataset.load(recap_dump, 64, gamma=0.9), path, error=BadDumpError)


def test_recap_dump_with_another_column_layout_is_refused(recap_dump):
    """Right format (a checked manifest) with wrong contents: a column missing."""
    shutil.rmtree(recap_dump / "rows")
    _rows().exclude("advantage").memmap(recap_dump / "rows")
    (recap_dump / MANIFEST).unlink()
    write_manifest(recap_dump, rows=30, what="RECAP dataset")
    _refused(lambda: RecapDataset.load(recap_dump, 64, gamma=0.9), "advantage",
             error=BadDumpError)


def test_recap_dump_with_other_row_count_is_refused(recap_dump):
    (recap_dump / MANIFEST).unlink()
    write_manifest(recap_dump, rows=90, what="RECAP dataset")
    _refused(lambda: RecapDataset.load(recap_dump, 64, gamma=0.9), "90", error=BadDumpError)


def test_recap_manifest_with_a_bad_entry_is_refused(recap_dump):
    manifest = json.loads((recap_dump / MANIFEST).read_text())
    manifest["files"]["recap_dataset.json"] = {"bytes": "many"}
    (recap_dump / MANIFEST).write_text(json.dumps(manifest))
    _refused(lambda: RecapDataset.load(recap_dump, 64, gamma=0.9), "recap_dataset.json",
             error=BadDumpError)


def test_recap_dump_round_trip_is_exact(recap_dump):
    back = RecapDataset.load(recap_dump, 64, gamma=0.9)
    assert len(back) == 30 and (back.data() == _rows()).all()
    bigger = RecapDataset.load(recap_dump, 200, gamma=0.9)
    assert bigger.capacity == 200 and (bigger.data() == _rows()).all()


@pytest.mark.parametrize("damage", DAMAGE)
@pytest.mark.parametrize("target", ["state", MANIFEST, "meta.json"])
def test_damaged_demo_dataset_is_refused(demo_dir, damage, target):
    td = demo_dir / "td"
    path = td / target if target != "state" else _memmap_of(td)
    DAMAGE[damage](path)
    _refused(lambda: load_demos(demo_dir), path, error=BadDumpError)


@pytest.mark.parametrize("damage", ["truncated", "empty"])
def test_damaged_legacy_demo_dataset_is_refused(demo_dir, damage):
    """Without a manifest, a memory map whose size does not fit its shape is still refused."""
    (demo_dir / "td" / MANIFEST).unlink()
    path = _memmap_of(demo_dir / "td")
    DAMAGE[damage](path)
    _refused(lambda: load_demos(demo_dir), path, "truncated", error=BadDumpError)


def test_legacy_demo_dataset_still_loads(demo_dir, demo_source):
    (demo_dir / "td" / MANIFEST).unlink()
    old, new = load_demos(demo_dir), load_demos(demo_source)
    assert (old.td == new.td).all() and old.meta == new.meta


@pytest.mark.parametrize("damage", ["truncated", "empty", "random"])
def test_damaged_checkpoint_is_refused(checkpoint_file, damage):
    DAMAGE[damage](checkpoint_file)
    _refused(lambda: load_checkpoint(checkpoint_file, restore_rng=False), checkpoint_file)


@pytest.mark.parametrize("damage", ["truncated", "empty", "random"])
def test_damaged_token_book_is_refused(book_file, tmp_path, damage):
    path = Path(shutil.copy(book_file, tmp_path / "book.pt"))
    DAMAGE[damage](path)
    _refused(lambda: TokenBook.load(path), path)


@pytest.mark.parametrize("damage", ["truncated", "empty", "random"])
def test_damaged_cell_record_is_refused(tmp_path, damage):
    path = _cell_dir(tmp_path) / "a.json"
    path.write_text(json.dumps({"schema": "x", "version": 1, "result": {"a": 1}}))
    DAMAGE[damage](path)
    _refused(lambda: load_cells(tmp_path / "results"), path)


# --- the rule, on the source -------------------------------------------------------------

def _calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            owner = func.value.id if isinstance(func, ast.Attribute) and isinstance(
                func.value, ast.Name) else None
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            yield node, owner, name


def _kw(node, name):
    return next((k.value for k in node.keywords if k.arg == name), None)


def _violations(path: Path, root: Path = ROOT) -> list[str]:
    found = []
    for node, owner, name in _calls(ast.parse(path.read_text(), str(path))):
        where = f"{path.relative_to(root)}:{node.lineno}"
        weights_only = _kw(node, "weights_only")
        allow_pickle = _kw(node, "allow_pickle")
        if owner in ("pickle", "cloudpickle", "dill") and name in ("load", "loads", "Unpickler"):
            found.append(f"{where}: {owner}.{name}")
        elif owner == "torch" and name == "load" and not (
                isinstance(weights_only, ast.Constant) and weights_only.value is True):
            found.append(f"{where}: torch.load without weights_only=True")
        elif allow_pickle is not None and not (
                isinstance(allow_pickle, ast.Constant) and allow_pickle.value is False):
            found.append(f"{where}: allow_pickle not False")
        elif isinstance(node.func, ast.Name) and name in ("eval", "exec"):
            found.append(f"{where}: {name}()")
        elif name in ("load_memmap", "load_memmap_", "memmap_refresh_") or (
                name == "loads" and owner not in ("json",)):
            found.append(f"{where}: {name}() (a TorchRL/tensordict loader that may unpickle)")
    return found


def test_no_load_path_unpickles():
    files = [p for d in ("torchrl_extoken", "benchmarks", "scripts", "examples")
             for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(files) > 50
    found = [v for p in files for v in _violations(p)]
    assert not found, "\n".join(found)


def test_scan_catches_each_forbidden_call(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import pickle, torch, numpy as np\npickle.load(f)\ntorch.load(p)\n"
                   "torch.load(p, weights_only=False)\nnp.load(p, allow_pickle=True)\n"
                   "eval('1')\nrb.loads(path)\nTensorDict.load_memmap(p)\n"
                   "torch.load(p, weights_only=True)\njson.loads(s)\nmodel.eval()\n")
    assert len(_violations(bad, tmp_path)) == 7


def test_manifest_lists_every_file_with_its_layout(recap_dump):
    manifest = json.loads((recap_dump / MANIFEST).read_text())
    on_disk = {str(p.relative_to(recap_dump)) for p in recap_dump.rglob("*")
               if p.is_file() and p.name != MANIFEST}
    assert set(manifest["files"]) == on_disk and manifest["rows"] == 30
    state = manifest["tensors"][os.path.join("rows", "observation", "state.memmap")]
    assert state == {"shape": [30, 5], "dtype": "torch.float32"}
    assert all(len(f["sha256"]) == 64 and f["bytes"] >= 0 for f in manifest["files"].values())


def test_demo_save_over_an_existing_dataset_leaves_no_stray_folder(demo_source, tmp_path):
    demos = load_demos(demo_source)
    first = demos.save(tmp_path / "d")
    again = load_demos(first.path).save(tmp_path / "d")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    assert (again.td == demos.td).all()


@pytest.fixture(scope="module")
def recap_start():
    from torchrl_extoken.recipes import prepare_rl

    return prepare_rl("spatial", tasks=[0], demos_per_task=4, warmup_steps=20,
                      selector_warmup_steps=5, K=2, progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncated", "nan", "prefetch.pkl"])
def test_train_recap_resume_refuses_a_damaged_dump(recap_start, tmp_path, marker, damage):
    """End to end: a run's own dump, damaged after the run, is refused by its resume."""
    import sys

    if str(ROOT / "tests") not in sys.path:
        sys.path.insert(0, str(ROOT / "tests"))
    import test_recap as recap_tests

    start = recap_start
    out = tmp_path / "run"
    recap_tests._run(start, out, steps=1)
    dump = out / load_checkpoint(out / "checkpoint.pt", restore_rng=False).extra["dataset"]
    if damage == "prefetch.pkl":
        target = dump / "prefetch.pkl"
        target.write_bytes(_evil_bytes(marker))
    else:
        target = _memmap_of(dump / "rows")
        DAMAGE[damage](target)
    _refused(lambda: recap_tests._run(start, out, steps=1), target.name, error=BadDumpError)


# --- the prepare_rl cache's record -------------------------------------------------------

def _cache_record(tmp_path, write) -> Path:
    record = tmp_path / "cache" / "prepare_rl.json"
    record.parent.mkdir()
    record.write_text(json.dumps({"suite": "spatial", "tasks": [0], "demos_per_task": 2,
                                  "seed": 0, "demo_modes": "sample",
                                  "blocked_tokens": "none"}))
    write(record)
    return record


#: damage done to a good record, and a fragment its error must name beside the file
_RECORD_FAULTS = {
    "truncated": (_truncate, "not JSON"),
    "empty": (_empty, "not JSON"),
    "random": (_random, "not UTF-8"),
    "nan-bytes": (_nan, "prepare_rl cache record"),
    "a-list": (lambda p: p.write_text("[1, 2]"), "expected a JSON object"),
    "a-number": (lambda p: p.write_text("3"), "expected a JSON object"),
    "another-layout": (lambda p: p.write_text(json.dumps(
        {"version": 2, "settings": json.loads(p.read_text())})), "unknown keys ['settings', "
        "'version']"),
    "keys-missing": (lambda p: p.write_text(json.dumps({"suite": "spatial"})),
                     "no ['demos_per_task', 'seed']"),
    "seed-a-string": (lambda p: p.write_text(p.read_text().replace('"seed": 0', '"seed": "0"')),
                      "seed='0'"),
    "tasks-a-string": (lambda p: p.write_text(p.read_text().replace('[0]', '"0"')),
                       "tasks='0'"),
    "demos-a-bool": (lambda p: p.write_text(p.read_text().replace(
        '"demos_per_task": 2', '"demos_per_task": true')), "demos_per_task=True"),
}


@pytest.mark.parametrize("fault", sorted(_RECORD_FAULTS))
def test_damaged_prepare_rl_record_is_refused(tmp_path, fault):
    """Refused naming the file before any demo is made (an empty cache folder otherwise)."""
    from torchrl_extoken.recipes import prepare_rl

    damage, names = _RECORD_FAULTS[fault]
    record = _cache_record(tmp_path, damage)
    _refused(lambda: prepare_rl("spatial", tasks=[0], demos_per_task=2, K=2, warmup_steps=1,
                                selector_warmup_steps=1, progress=False, path=record.parent),
             record, names, surface="file: prepare_rl.json")
    assert sorted(p.name for p in record.parent.iterdir()) == ["prepare_rl.json"]

